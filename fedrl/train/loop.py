"""Algorithm 1, in process: federated MAPPO with a shared encoder and private heads.

One round ``r``:

1. the server's encoder ``Phi^r`` is loaded into every client (mode ``fl``; ``local`` keeps
   each client's own, ``central`` has one encoder for all);
2. all microgrids act in the cluster environment for ``E_ep`` episodes of ``K`` steps (shared
   out over ``envs`` copies, each choosing the actions in its own worker process:
   :mod:`fedrl.agent.rollout`), each client sampling its own Gaussian policy on its own
   observation, normalised by its private running statistics;
3. each client computes GAE on its own transitions (bootstrapping at the K-step truncation)
   and runs the PPO update (10 epochs, minibatch 64; with several env copies the idle
   workers share the clients' updates out, the same numbers as one at a time here);
4. each client reports its encoder update ``Delta Phi_i`` (flattened; clipped and noised per
   ``eq:dp_clip`` when DP is on), its windowed mean reward ``R_i``, its round's detection
   quality ``eta_q,i = F1 (1 - FPR)`` and its sample count ``n_i``; Byzantine clients corrupt
   theirs (:mod:`fedrl.federation.byzantine`; ``label_flip`` trains on negated rewards);
5. the server aggregates with ``make_aggregator(rule)``, ``Phi^{r+1} = Phi^r + update``,
   advances the DP accountant, and the round's metrics and checkpoint are written.

Everything random is a function of the run's seed and the round (episode seeds, action noise,
minibatch order, DP noise, Byzantine noise), never of a stream carried from round to round:
so a run resumed from its checkpoint continues exactly as the uninterrupted one, and the
number of environment copies changes the speed, not the result.

Steps 1-4 are one client's work (:meth:`Trainer.local_round`), step 5 the server's
(:class:`fedrl.train.server.Server`): a trainer built for some of the microgrids only
(``agents=``, scheduled ties) is what a Flower client runs (:mod:`fedrl.flower`), with the same
code. With ``ties="scheduled"`` every MG steps against the tie schedule the server publishes
at the start of the round (:func:`fedrl.train.server.tie_schedule`) instead of its neighbours'
requests of the same step.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from detection import detection_metrics
from fedrl.agent.networks import (
    ActionMap,
    ActorCritic,
    Encoder,
    encoder_vector,
    load_encoder_vector,
)
from fedrl.agent.normalizer import RunningMeanStd
from fedrl.agent.ppo import RolloutBuffer, make_optimizer, ppo_update, update_elsewhere
from fedrl.agent.rollout import AgentPolicy, EpisodeSpec, collect_episodes
from fedrl.agent.vector import VectorCluster
from fedrl.federation.aggregation import ClientReport
from fedrl.federation.byzantine import flip_rewards
from fedrl.federation.privacy import privatize
from fedrl.train.config import ConfigError, TrainConfig
from fedrl.train.runfolder import RunFolder
from fedrl.train.seeds import (
    STREAM_ACTION,
    STREAM_DP,
    STREAM_EPISODE,
    STREAM_INIT,
    STREAM_MINIBATCH,
    STREAM_MTD,
)
from fedrl.train.seeds import seed as _seed
from fedrl.train.server import (
    Server,
    Upload,
    byzantine_schedule,
    merge_row,
    server_row,
    tie_schedule,
)

# what the round's metrics read of every step's infos (the rest stays in the worker)
INFO_KEYS = ("attack", "detector", "reward_terms", "delta_cost", "shed_mw", "islanded",
             "mtd_effort")


@dataclass
class Client:
    """One microgrid's learner: its model, optimiser and private normaliser."""

    name: str
    index: int
    model: ActorCritic
    optimizer: torch.optim.Optimizer | None
    obs_rms: RunningMeanStd
    action_map: ActionMap
    ret_rms: RunningMeanStd | None = None       # discounted returns: the reward scale

    @property
    def act_dim(self) -> int:
        return self.action_map.size


def initial_encoder(cfg: TrainConfig, obs_dim: int) -> np.ndarray:
    """The server's ``Phi^0`` without building any client: the encoder MG 1's model starts
    with (every model seeds torch with its MG's init stream and builds its encoder first), so
    a Flower server broadcasts the same first encoder as the in-process trainer (on as many
    torch threads: the orthogonal initialisation's QR depends on them)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_seed(cfg.seed, STREAM_INIT, 0))
            enc = Encoder(obs_dim, cfg.hidden, cfg.embed)
    finally:
        torch.set_num_threads(threads)
    return torch.nn.utils.parameters_to_vector(enc.parameters()).detach().numpy() \
        .astype(np.float32)


@dataclass
class LocalRound:
    """The clients' side of a round: what each reports to the server, and its own records."""

    per: dict[str, dict]                 # each client's detection and reward metrics
    ppo: dict[str, dict]                 # each client's PPO statistics
    uploads: list[Upload] = field(default_factory=list)      # mode fl only
    env_s: float = 0.0
    learn_s: float = 0.0


class Trainer:
    """The round loop of Algorithm 1 over one run folder (``run=None``: in memory only).

    ``agents`` builds the clients of these microgrids only (scheduled ties, mode ``fl``, the
    private critic): a Flower client's share of the work, with no server of its own.
    ``dp_entropy`` mixes a client-private number into the DP noise streams, so that a server
    knowing the run's seed cannot reproduce the noise (the Flower deployment's clients)."""

    def __init__(self, cfg: TrainConfig, run: RunFolder | None = None, *,
                 calibration: dict | None = None,
                 on_round: Callable[[dict], None] | None = None,
                 agents: Sequence[str] | None = None, dp_entropy: int | None = None) -> None:
        if cfg.episodes % cfg.envs:
            raise ConfigError(f"episodes ({cfg.episodes}) must be a multiple of envs "
                              f"({cfg.envs}): every copy runs the same number of episodes")
        if agents is not None and (cfg.ties != "scheduled" or cfg.mode != "fl"
                                   or cfg.critic != "private"):
            raise ConfigError("a trainer of some of the microgrids needs ties scheduled, mode "
                              "fl and the private critic (nothing else may read another MG)")
        self.cfg = cfg
        self.run = run
        self.on_round = on_round
        self.dp_entropy = dp_entropy
        torch.set_num_threads(cfg.torch_threads)
        self.env_kwargs = {"preset": cfg.preset, "seed": cfg.seed, **cfg.env}
        if cfg.ties == "scheduled":
            self.env_kwargs["ties"] = "scheduled"
        if calibration is None:
            from fedrl.env import make_env
            probe = make_env(**self.env_kwargs)
            probe.reset(seed=cfg.seed)
            calibration = probe.calibration_state()
        self.calibration = calibration
        if agents is not None:
            self.env_kwargs["agents"] = tuple(agents)
        self.vec = VectorCluster({**self.env_kwargs, "calibration": calibration}, cfg.envs)
        self._spaces()
        self.clients = self._make_clients()
        # the server of the in-process engine; a trainer of some microgrids has none
        self.server = Server(cfg, encoder_vector(self.clients[0].model)) \
            if cfg.mode == "fl" and agents is None else None
        self.byzantine = byzantine_schedule(cfg)      # label_flip is the client's own doing
        self.rounds_done = 0
        self.reward_history: list[list[float]] = [[] for _ in self.clients]
        # clients that run PPO (None: all); the others act with frozen models (a transfer study)
        self.trainable: set[int] | None = None

    # what the in-process server holds, under the names the trainer always had
    @property
    def global_vec(self) -> np.ndarray | None:
        return None if self.server is None else self.server.global_vec

    @property
    def accountant(self):
        return None if self.server is None else self.server.accountant

    @property
    def last_uploads(self) -> list[bytes]:
        return [] if self.server is None else self.server.last_uploads

    # ------------------------------------------------------------------ setup
    def _spaces(self) -> None:
        from fedrl.env import make_env
        env = self.vec.local or make_env(**self.env_kwargs, calibration=self.calibration)
        self.agents = list(env.possible_agents)
        self.indices = [m.index for m in env.mgs]           # in the whole cluster
        self.obs_dim = int(env.observation_space(self.agents[0]).shape[0])
        self.bounds = {a: (env.mgs[i].low.copy(), env.mgs[i].high.copy())
                       for i, a in enumerate(self.agents)}
        self.dfacts_slices = [m.slices[0] for m in env.mgs]
        self.k_steps = env.config.k_steps
        self.dt_h = env.cluster.dt_h

    def _action_map(self, i: int) -> ActionMap:
        low, high = self.bounds[self.agents[i]]
        amp = self.dfacts_slices[i] if self.cfg.mtd_action == "amplitude" else None
        return ActionMap(low, high, amp, shared=self.cfg.mtd_shared)

    def _make_clients(self) -> list[Client]:
        cfg = self.cfg
        crit = len(self.agents) if cfg.critic == "central" else 1
        models = []
        shared = None
        for p, a in enumerate(self.agents):
            i = self.indices[p]
            low, high = self.bounds[a]
            amap = self._action_map(p)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(_seed(cfg.seed, STREAM_INIT, i))
                # the policy starts at the operator's status quo: no MTD, no BES or tie
                # request, connected (alpha_iso = 0, the bottom of its range)
                null = amap.status_quo()
                if amap.mtd is not None:
                    null[amap.mtd] = 2.0 * cfg.mtd_init - 1.0
                log_std = np.full(amap.size, cfg.log_std_init)
                log_std[amap.mtd or self.dfacts_slices[p]] = cfg.log_std_dfacts
                m = ActorCritic(self.obs_dim, amap.size, hidden=cfg.hidden, embed=cfg.embed,
                                head_hidden=cfg.head_hidden, log_std_init=log_std,
                                critic_inputs=crit, mean_init=null,
                                beta=amap.mtd if cfg.mtd_dist == "beta" else None)
            if cfg.mode == "central":
                if shared is None:
                    shared = m.encoder
                m.encoder = shared
            models.append(m)
        if cfg.mode == "fl":                      # every client starts from the server's Phi^0
            phi0 = encoder_vector(models[0])
            for m in models[1:]:
                load_encoder_vector(m, phi0)
        clients = []
        joint = make_optimizer(models, cfg.ppo) if cfg.mode == "central" else None
        for p, (a, m) in enumerate(zip(self.agents, models)):
            opt = joint if joint is not None else make_optimizer([m], cfg.ppo)
            clients.append(Client(a, self.indices[p], m, opt, RunningMeanStd((self.obs_dim,)),
                                  self._action_map(p), RunningMeanStd(())))
        self.joint_optimizer = joint
        return clients

    # ------------------------------------------------------------------ one round
    def rollout_args(self, r: int) -> list[tuple]:
        """Round ``r``'s rollouts as :func:`collect_episodes`' arguments per env copy: every
        client's policy, and copy ``j``'s episodes ``j, j + n, ...`` with their seeds."""
        cfg, n_env = self.cfg, self.cfg.envs
        policies = [AgentPolicy(c.name, c.index, c.model, c.obs_rms, c.action_map)
                    for c in self.clients]
        specs = [EpisodeSpec(e, _seed(cfg.seed, STREAM_EPISODE, r, e),
                             {c.index: _seed(cfg.seed, STREAM_ACTION, r, e, c.index)
                              for c in self.clients},
                             {c.index: _seed(cfg.seed, STREAM_MTD, r, e, c.index)
                              for c in self.clients})
                 for e in range(cfg.episodes)]
        return [(policies, specs[j::n_env], self.k_steps, cfg.critic == "central", INFO_KEYS,
                 cfg.torch_threads) for j in range(n_env)]

    def _collect(self, r: int) -> tuple[dict[int, RolloutBuffer], dict[int, list[dict]],
                                        dict[int, np.ndarray]]:
        """``E_ep`` episodes over the env copies, each choosing its own actions where it lives;
        per client (by its index) its buffer, infos and raw observations, episodes in order
        whatever the number of copies."""
        n_env = self.cfg.envs
        per_copy = self.vec.run(collect_episodes, self.rollout_args(r))
        episodes = [per_copy[e % n_env][e // n_env] for e in range(self.cfg.episodes)]
        bufs = {c.index: RolloutBuffer() for c in self.clients}
        infos: dict[int, list[dict]] = {c.index: [] for c in self.clients}
        raw: dict[int, list[np.ndarray]] = {c.index: [] for c in self.clients}
        for ep in episodes:
            for c in self.clients:
                for k, vals in ep.buffers[c.index].data.items():
                    bufs[c.index].data[k].extend(vals)
                infos[c.index].extend(ep.infos[c.index])
                raw[c.index].extend(ep.raw[c.index])
        return bufs, infos, {i: np.stack(x) for i, x in raw.items()}

    def _update_clients(self, r: int, todo: list[tuple[Client, dict]]) -> dict[str, dict]:
        """Each client's own PPO update on its batch. With several env copies the workers,
        idle between rollouts, share them out (client ``k`` of ``todo`` to copy ``k mod n``) and
        the updated states are loaded back: the same numbers as here, one update at a time."""
        cfg, n = self.cfg, self.cfg.envs
        seeds = [_seed(cfg.seed, STREAM_MINIBATCH, r, c.index) for c, _ in todo]
        if n == 1 or len(todo) < 2:
            return {c.name: ppo_update([c.model], c.optimizer, [b], cfg.ppo,
                                       torch.Generator().manual_seed(s))
                    for (c, b), s in zip(todo, seeds)}
        jobs = [(c.model, c.optimizer, b, cfg.ppo, s, cfg.torch_threads)
                for (c, b), s in zip(todo, seeds)]
        done = self.vec.run(update_elsewhere, [(jobs[j::n],) for j in range(n)])
        stats = {}
        for k, (c, _) in enumerate(todo):
            model_state, optimizer_state, stats[c.name] = done[k % n][k // n]
            c.model.load_state_dict(model_state)
            c.optimizer.load_state_dict(optimizer_state)
        return stats

    def _discounted(self, rewards: np.ndarray, ends: list[bool]) -> np.ndarray:
        """The running discounted return ``G_t = gamma G_{t-1} + r_t`` of every step, restarted
        at each episode (what reward scaling normalises by)."""
        out = np.empty(len(rewards))
        g, start = 0.0, True
        for t, r in enumerate(rewards):
            g = r if start else self.cfg.ppo.gamma * g + r
            out[t] = g
            start = bool(ends[t])
        return out

    def _client_metrics(self, infos: list[dict]) -> dict:
        m = detection_metrics([x["attack"]["active"] for x in infos],
                              [x["detector"]["flag"] for x in infos],
                              [x["attack"]["burst_id"] + 100 * x["episode"]
                               if x["attack"]["active"] else -1 for x in infos],
                              [x["attack"]["kind"] for x in infos])
        stl = m["by_kind"].get("stealthy", {})
        spr = m["by_kind"].get("sparse", {})
        rewards = [x["reward_terms"] for x in infos]
        step_r = [sum(t.values()) for t in rewards]
        ep_r = float(np.sum(step_r)) / max(1, len(step_r) / self.k_steps)
        nan = float("nan")
        return {"episodic_reward": ep_r, "step_reward": float(np.mean(step_r)),
                "step_recall": m["recall"], "burst_recall": m["burst_recall"],
                "stealthy_step_recall": stl.get("recall", nan),
                "stealthy_burst_recall": stl.get("burst_recall", nan),
                "sparse_step_recall": spr.get("recall", nan),
                "sparse_burst_recall": spr.get("burst_recall", nan),
                "precision": m["precision"], "fpr": m["fpr"], "f1": m["f1"],
                "eta_q": m["eta_q"], "tp": m["tp"], "fp": m["fp"], "fn": m["fn"],
                "tn": m["tn"],
                "delta_cost": float(np.mean([x["delta_cost"] for x in infos])),
                "shed_mwh": float(np.sum([x["shed_mw"] for x in infos]) * self.dt_h),
                "islanded_fraction": float(np.mean([x["islanded"] for x in infos])),
                "islanding_events": int(sum(
                    1 for a, b in zip([None] + infos[:-1], infos)
                    if b["islanded"] and not (a is not None and a["episode"] == b["episode"]
                                              and a["islanded"]))),
                "mtd_effort": float(np.mean([x["mtd_effort"] for x in infos]))}

    def run_round(self, r: int) -> dict:
        """One round in process: every client's :meth:`local_round`, then the server's."""
        cfg = self.cfg
        t0 = time.perf_counter()
        schedule = tie_schedule(cfg, r) if cfg.ties == "scheduled" else None
        local = self.local_round(r, self.global_vec, schedule)
        agg_info: dict = {}
        if cfg.mode == "fl":
            agg_info = self.server.federate(r, local.uploads)
        epsilon = self.server.epsilon() if self.server is not None else None
        self.rounds_done = r + 1
        timing = {"wall_s": time.perf_counter() - t0, "env_s": local.env_s,
                  "learn_s": local.learn_s,
                  "env_steps_per_s": cfg.episodes * self.k_steps / max(local.env_s, 1e-9)}
        row = merge_row(server_row(r, agg_info, epsilon, timing), local.per, local.ppo)
        if self.run is not None:
            self.run.append_metrics(row)
            self.run.save_checkpoint(self.rounds_done, self.state_dict())
        if self.on_round is not None:
            self.on_round(row)
        return row

    def local_round(self, r: int, global_vec: np.ndarray | None = None,
                    schedule: np.ndarray | None = None) -> LocalRound:
        """Steps 1-4 of round ``r`` for this trainer's clients: load the server's encoder
        ``global_vec`` (mode ``fl``), act for ``E_ep`` episodes (against the published tie
        ``schedule`` with scheduled ties), the PPO updates, and the uploads."""
        cfg = self.cfg
        if (schedule is None) != (cfg.ties != "scheduled"):
            raise ValueError("a tie schedule is needed with scheduled ties, and only then")
        # torch's thread count is the calling thread's: a trainer driven from another thread
        # (a Flower ClientApp) would otherwise run its policy on more threads, other numbers
        torch.set_num_threads(cfg.torch_threads)
        t0 = time.perf_counter()
        if cfg.mode == "fl":
            for c in self.clients:
                load_encoder_vector(c.model, global_vec)
        if schedule is not None:
            self.vec.call("set_tie_schedule", schedule)
        bufs, infos, raw = self._collect(r)
        t_env = time.perf_counter() - t0
        per = {c.name: self._client_metrics(infos[c.index]) for c in self.clients}
        # local PPO updates
        label_flip = {b.client for b in self.byzantine.clients
                      if b.attack == "label_flip" and b.active(r)}
        batches = []
        for c in self.clients:
            rewards = np.asarray(bufs[c.index].data["rewards"], float)
            if c.index in label_flip:
                rewards = flip_rewards(rewards)
            # reward scaling: divided by the running std of the discounted return (of the
            # rounds before this one: an order-free, resumable statistic), clipped to +-10
            scale = float(np.sqrt(c.ret_rms.var + 1e-8)) if c.ret_rms.count > 1 else 1.0
            bufs[c.index].data["rewards"] = list(np.clip(rewards / scale, -10.0, 10.0))
            batches.append(bufs[c.index].batch(cfg.ppo))
            c.ret_rms.update(self._discounted(rewards, bufs[c.index].data["ends"]))
        ppo_stats = {}
        if cfg.mode == "central":
            g = torch.Generator().manual_seed(_seed(cfg.seed, STREAM_MINIBATCH, r, 99))
            st = ppo_update([c.model for c in self.clients], self.joint_optimizer, batches,
                            cfg.ppo, g)
            ppo_stats = {c.name: st for c in self.clients}
        else:
            todo = [(c, b) for c, b in zip(self.clients, batches)    # a frozen client acts
                    if self.trainable is None or c.index in self.trainable]  # but never learns
            ppo_stats = self._update_clients(r, todo)
        for c in self.clients:                      # statistics for the next round's inputs
            c.obs_rms.update(raw[c.index])
        t_learn = time.perf_counter() - t0 - t_env
        for p, c in enumerate(self.clients):
            self.reward_history[p].append(per[c.name]["step_reward"])
        uploads = self._uploads(r, per, {i: len(b) for i, b in bufs.items()}, global_vec) \
            if cfg.mode == "fl" else []
        return LocalRound(per, ppo_stats, uploads, t_env, t_learn)

    def _uploads(self, r: int, per: dict, sizes: dict[int, int],
                 global_vec: np.ndarray) -> list[Upload]:
        """Every client's upload: ``Delta Phi_i = Phi_i - Phi^r`` (clipped and noised per
        ``eq:dp_clip`` from the client's own stream), ``R_i``, ``eta_q,i`` and ``n_i``."""
        cfg = self.cfg
        out = []
        for p, c in enumerate(self.clients):
            delta = encoder_vector(c.model) - global_vec
            if cfg.dp_sigma > 0:
                parts = (cfg.seed, STREAM_DP, r, c.index) + \
                    (() if self.dp_entropy is None else (self.dp_entropy,))
                delta, _ = privatize(delta, cfg.dp_clip, cfg.dp_sigma,
                                     np.random.default_rng(_seed(*parts)))
            hist = self.reward_history[p][-cfg.reward_window:]
            report = ClientReport(reward=float(np.mean(hist)),
                                  quality=float(per[c.name]["eta_q"]),
                                  n_samples=float(sizes[c.index]))
            out.append(Upload(c.index, c.name, np.asarray(delta, np.float32), report))
        return out

    # ------------------------------------------------------------------ the run
    def train(self, rounds: int | None = None) -> list[dict]:
        rows = []
        stop = self.cfg.rounds if rounds is None else min(self.cfg.rounds,
                                                          self.rounds_done + rounds)
        for r in range(self.rounds_done, stop):
            rows.append(self.run_round(r))
        if self.rounds_done >= self.cfg.rounds and self.run is not None:
            self.run.save_final(self.final_state())
        return rows

    def close(self) -> None:
        self.vec.close()

    # ------------------------------------------------------------------ state
    def deployed_models(self, global_vec: np.ndarray | None = None) -> list[ActorCritic]:
        """The clients' models as they act after training: in ``fl`` with the server's final
        encoder (``global_vec``, by default the in-process server's)."""
        if self.cfg.mode == "fl":
            for c in self.clients:
                load_encoder_vector(c.model, self.global_vec if global_vec is None
                                    else global_vec)
        return [c.model for c in self.clients]

    def state_dict(self) -> dict:
        return {"rounds_done": self.rounds_done, "config": self.cfg.to_dict(),
                "global": None if self.global_vec is None else self.global_vec.copy(),
                "clients": [{"model": c.model.state_dict(),
                             "optimizer": c.optimizer.state_dict()
                             if self.joint_optimizer is None else None,
                             "obs_rms": c.obs_rms.state_dict(),
                             "ret_rms": c.ret_rms.state_dict()} for c in self.clients],
                "joint_optimizer": None if self.joint_optimizer is None
                else self.joint_optimizer.state_dict(),
                "accountant": None if self.accountant is None
                else self.accountant.state_dict(),
                "reward_history": [list(h) for h in self.reward_history]}

    def load_state_dict(self, state: dict) -> None:
        self.rounds_done = int(state["rounds_done"])
        if state["global"] is not None and self.server is not None:
            self.server.global_vec = np.asarray(state["global"], np.float32).copy()
        for c, s in zip(self.clients, state["clients"]):
            c.model.load_state_dict(s["model"])
            if s["optimizer"] is not None:
                c.optimizer.load_state_dict(s["optimizer"])
            c.obs_rms.load_state_dict(s["obs_rms"])
            c.ret_rms.load_state_dict(s["ret_rms"])
        if state.get("joint_optimizer") is not None:
            self.joint_optimizer.load_state_dict(state["joint_optimizer"])
        if state.get("accountant") is not None and self.accountant is not None:
            self.accountant.load_state_dict(state["accountant"])
        self.reward_history = [list(h) for h in state["reward_history"]]

    def final_state(self, global_vec: np.ndarray | None = None) -> dict:
        """``final/model.pt``: every client's deployed model, the bounds, the calibration."""
        models = self.deployed_models(global_vec)
        return {"config": self.cfg.to_dict(), "agents": self.agents, "obs_dim": self.obs_dim,
                "dfacts_slices": [[s.start, s.stop] for s in self.dfacts_slices],
                "models": [m.state_dict() for m in models],
                "obs_rms": [c.obs_rms.state_dict() for c in self.clients],
                "bounds": {a: [lo.tolist(), hi.tolist()] for a, (lo, hi) in self.bounds.items()},
                "calibration": self.calibration}
