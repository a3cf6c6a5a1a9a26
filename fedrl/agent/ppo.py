"""PPO, read top to bottom: a rollout buffer, GAE, and one clipped-surrogate update (CleanRL's
single-file PPO is the model), plus :func:`train_gym`, the same code training a single
gymnasium agent so that the learner can be checked against published results before any
microgrid result is trusted (``benchmarks/bench_ppo_reference.py``).

The loss of one agent on a minibatch is ``eq:clip``'s
``-L_clip + c_v L_V - c_e H`` with

* ``L_clip = mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))``, ``rho`` the probability ratio
  and ``A`` the GAE advantages, normalised per minibatch;
* ``L_V = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2))`` (value
  clipping);
* ``H`` the policy's entropy.

Gradients are clipped to a global norm, Adam runs with ``eps = 1e-5`` and two learning rates:
the encoder and the actor head at the actor's, the critic head at the critic's (the paper's
3e-4 and 1e-3). Episodes of the microgrid environment end by truncation after K steps, which
is not a termination: GAE bootstraps from ``V`` of the last observation there.

:func:`ppo_update` takes lists: one agent and its batch normally, every microgrid's at once
when one encoder is trained on all of them (the ``central`` mode), the losses summed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from fedrl.agent.networks import ActorCritic, to_env_action
from fedrl.agent.normalizer import RunningMeanStd


@dataclass
class PPOConfig:
    """PPO settings; the defaults are the paper's (Experimental Setup) where it gives them and
    the well-tested PPO details elsewhere."""

    lr_actor: float = 3e-4          # the encoder and the actor head
    lr_critic: float = 1e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    epochs: int = 10
    minibatch: int = 64
    adam_eps: float = 1e-5
    clip_vloss: bool = True
    norm_adv: bool = True
    target_kl: float | None = None  # stop an update's epochs early beyond this KL (None: never)

    def __post_init__(self) -> None:
        for name in ("lr_actor", "lr_critic", "clip", "max_grad_norm", "adam_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1):
            raise ValueError("need 0 < gamma <= 1 and 0 <= gae_lambda <= 1")
        if self.epochs < 1 or self.minibatch < 1:
            raise ValueError("epochs and minibatch must be >= 1")
        if self.ent_coef < 0 or self.vf_coef < 0:
            raise ValueError("ent_coef and vf_coef must be >= 0")

    def to_dict(self) -> dict:
        return asdict(self)


def make_optimizer(models: list[ActorCritic], cfg: PPOConfig) -> torch.optim.Adam:
    """Adam over the models' parameters (a shared encoder counted once): the encoder and
    actor heads at ``lr_actor``, the critic heads at ``lr_critic``."""
    seen: set[int] = set()
    actor, critic = [], []
    for m in models:
        for group, params in ((actor, list(m.encoder.parameters()) + list(m.actor.parameters())),
                              (critic, list(m.critic.parameters()))):
            for p in params:
                if id(p) not in seen:
                    seen.add(id(p))
                    group.append(p)
    return torch.optim.Adam([{"params": actor, "lr": cfg.lr_actor},
                             {"params": critic, "lr": cfg.lr_critic}], eps=cfg.adam_eps)


class RolloutBuffer:
    """Transitions of one agent, in time order, across episodes."""

    KEYS = ("obs", "actions", "logprobs", "rewards", "values", "next_values", "terminated",
            "ends", "critic_obs")

    def __init__(self) -> None:
        self.data: dict[str, list] = {k: [] for k in self.KEYS}

    def add(self, *, obs, action, logprob, reward, value, terminated=False, critic_obs=None):
        d = self.data
        d["obs"].append(np.asarray(obs, np.float32))
        d["actions"].append(np.asarray(action, np.float32))
        d["logprobs"].append(float(logprob))
        d["rewards"].append(float(reward))
        d["values"].append(float(value))
        d["terminated"].append(bool(terminated))
        d["ends"].append(False)
        d["next_values"].append(np.nan)             # filled by the next add or end_episode
        if critic_obs is not None:
            d["critic_obs"].append(np.asarray(critic_obs, np.float32))
        n = len(d["values"])
        if n >= 2 and not d["ends"][n - 2]:
            d["next_values"][n - 2] = d["values"][n - 1]

    def end_episode(self, last_value: float) -> None:
        """The episode ended after the last ``add``: bootstrap from ``last_value``
        (``V`` of the final observation; ignored if that step terminated)."""
        d = self.data
        if not d["values"]:
            return
        d["ends"][-1] = True
        d["next_values"][-1] = float(last_value)

    def __len__(self) -> int:
        return len(self.data["rewards"])

    def batch(self, cfg: PPOConfig) -> dict[str, torch.Tensor]:
        """Tensors for :func:`ppo_update`, with GAE advantages and returns."""
        d = self.data
        if d["ends"] and not d["ends"][-1]:
            raise ValueError("the last episode has not ended: call end_episode first")
        r = np.asarray(d["rewards"])
        v = np.asarray(d["values"])
        adv, ret = compute_gae(r, v, np.asarray(d["next_values"]), np.asarray(d["terminated"]),
                               np.asarray(d["ends"]), cfg.gamma, cfg.gae_lambda)
        out = {"obs": torch.as_tensor(np.stack(d["obs"])),
               "actions": torch.as_tensor(np.stack(d["actions"])),
               "logprobs": torch.as_tensor(np.asarray(d["logprobs"], np.float32)),
               "advantages": torch.as_tensor(adv.astype(np.float32)),
               "returns": torch.as_tensor(ret.astype(np.float32)),
               "values": torch.as_tensor(v.astype(np.float32))}
        if d["critic_obs"]:
            out["critic_obs"] = torch.as_tensor(np.stack(d["critic_obs"]))
        return out


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
                terminated: np.ndarray, ends: np.ndarray, gamma: float,
                lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over concatenated episodes.

    ``next_values[t]`` is ``V(s_{t+1})`` (for an episode's last step, ``V`` of its final
    observation: a truncation bootstraps from it); ``terminated[t]`` zeroes it; ``ends[t]``
    marks the last step of an episode (the recursion does not cross it). Returns
    ``(advantages, returns = advantages + values)``.
    """
    T = len(rewards)
    adv = np.zeros(T)
    carry = 0.0
    for t in range(T - 1, -1, -1):
        if ends[t]:
            carry = 0.0
        live = 0.0 if terminated[t] else 1.0
        delta = rewards[t] + gamma * next_values[t] * live - values[t]
        carry = delta + gamma * lam * live * carry
        adv[t] = carry
    return adv, adv + values


def clipped_loss(model: ActorCritic, mb: dict[str, torch.Tensor], cfg: PPOConfig
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    """``-L_clip + c_v L_V - c_e H`` on one minibatch, and its diagnostics."""
    newlogp, entropy, newv = model.evaluate(mb["obs"], mb["actions"], mb.get("critic_obs"))
    logratio = newlogp - mb["logprobs"]
    ratio = logratio.exp()
    adv = mb["advantages"]
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
    if cfg.clip_vloss:
        v_clip = mb["values"] + (newv - mb["values"]).clamp(-cfg.clip, cfg.clip)
        v_loss = 0.5 * torch.max((newv - mb["returns"]) ** 2,
                                 (v_clip - mb["returns"]) ** 2).mean()
    else:
        v_loss = 0.5 * ((newv - mb["returns"]) ** 2).mean()
    ent = entropy.mean()
    loss = pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean().item()
        clipfrac = ((ratio - 1).abs() > cfg.clip).float().mean().item()
    return loss, {"pg_loss": pg.item(), "v_loss": v_loss.item(), "entropy": ent.item(),
                  "approx_kl": approx_kl, "clipfrac": clipfrac}


def ppo_update(models: list[ActorCritic], optimizer: torch.optim.Optimizer,
               batches: list[dict[str, torch.Tensor]], cfg: PPOConfig,
               generator: torch.Generator | None = None) -> dict[str, float]:
    """``cfg.epochs`` passes over the batches in shuffled minibatches of ``cfg.minibatch``;
    with several models (one shared encoder) every step sums their minibatch losses. Returns
    the mean diagnostics of the last epoch and the explained variance of the values."""
    if len(models) != len(batches) or not models:
        raise ValueError("one batch per model")
    sizes = [len(b["rewards"] if "rewards" in b else b["advantages"]) for b in batches]
    params = [p for g in optimizer.param_groups for p in g["params"]]
    stats: dict[str, list[float]] = {}
    for _ in range(cfg.epochs):
        perms = [torch.randperm(n, generator=generator) for n in sizes]
        steps = max(int(np.ceil(n / cfg.minibatch)) for n in sizes)
        stats = {}
        kls = []
        for s in range(steps):
            total = 0.0
            for model, b, perm, n in zip(models, batches, perms, sizes):
                per = int(np.ceil(n / steps))
                idx = perm[s * per:(s + 1) * per]
                if idx.numel() == 0:
                    continue
                mb = {k: v[idx] for k, v in b.items()}
                loss, st = clipped_loss(model, mb, cfg)
                total = total + loss
                for k, v in st.items():
                    stats.setdefault(k, []).append(v)
                kls.append(st["approx_kl"])
            optimizer.zero_grad()
            total.backward()
            gn = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            stats.setdefault("grad_norm", []).append(float(gn))
            optimizer.step()
        if cfg.target_kl is not None and np.mean(kls) > cfg.target_kl:
            break
    out = {k: float(np.mean(v)) for k, v in stats.items()}
    with torch.no_grad():
        for i, b in enumerate(batches):
            y = b["returns"].numpy()
            var = float(np.var(y))
            pred = b["values"].numpy()
            out[f"explained_variance_{i}" if len(models) > 1 else "explained_variance"] = \
                float(1 - np.var(y - pred) / var) if var > 0 else float("nan")
    return out


def update_elsewhere(env, jobs: Sequence[tuple]) -> list[tuple[dict, dict, dict]]:
    """:func:`ppo_update` for each job ``(model, optimizer, batch, cfg, seed, threads)`` in the
    process this runs in (a :meth:`fedrl.agent.vector.VectorCluster.run` function: ``env``, the
    worker's environment, is not used), so that the workers idle between rollouts share the
    clients' updates. Returns each job's updated model and optimiser state dicts (to load
    into the originals) and its statistics; every update is that of the same call in the
    caller's process, bit for bit (same operations, same thread count, the minibatch order
    from ``seed``)."""
    out = []
    for model, optimizer, batch, cfg, seed, threads in jobs:
        torch.set_num_threads(threads)
        g = torch.Generator().manual_seed(seed)
        stats = ppo_update([model], optimizer, [batch], cfg, g)
        out.append((model.state_dict(), optimizer.state_dict(), stats))
    return out

# ---------------------------------------------------------------------------- gymnasium
def train_gym(env_id: str = "Pendulum-v1", total_steps: int = 100_000, seed: int = 0, *,
              n_envs: int = 4, n_steps: int = 1024, gamma: float = 0.9,
              gae_lambda: float = 0.95, lr: float = 1e-3, epochs: int = 10,
              minibatch: int = 64, ent_coef: float = 0.0, vf_coef: float = 0.5,
              clip: float = 0.2, max_grad_norm: float = 0.5, hidden: tuple[int, ...] = (64,),
              embed: int = 64, log_std_init: float = 0.0, normalize_reward: bool = True,
              anneal_lr: bool = True, torch_threads: int = 1) -> list[float]:
    """Train one PPO agent (this module's update, :class:`ActorCritic`) on a continuous-action
    gymnasium task; returns the undiscounted return of every finished episode, in order.

    The defaults are rl-baselines3-zoo's tuned PPO settings for Pendulum-v1 (4 envs, 1024
    steps per env per update, gamma 0.9, lr 1e-3, 10 epochs, minibatch 64, normalised
    observations and rewards), without its state-dependent exploration: this checks the
    learner, not a tuning.
    """
    import gymnasium as gym

    torch.set_num_threads(torch_threads)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    space = envs.single_action_space
    low, high = space.low.astype(float), space.high.astype(float)
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    model = ActorCritic(obs_dim, int(np.prod(space.shape)), hidden=hidden, embed=embed,
                        head_hidden=embed, log_std_init=log_std_init)
    cfg = PPOConfig(lr_actor=lr, lr_critic=lr, gamma=gamma, gae_lambda=gae_lambda, clip=clip,
                    ent_coef=ent_coef, vf_coef=vf_coef, max_grad_norm=max_grad_norm,
                    epochs=epochs, minibatch=minibatch)
    opt = make_optimizer([model], cfg)
    obs_rms = RunningMeanStd((obs_dim,))
    ret_rms = RunningMeanStd(())
    disc = np.zeros(n_envs)
    obs, _ = envs.reset(seed=seed)
    returns, ep_ret = [], np.zeros(n_envs)
    updates = max(1, total_steps // (n_envs * n_steps))
    for u in range(updates):
        if anneal_lr:
            frac = 1.0 - u / updates
            opt.param_groups[0]["lr"] = frac * lr
            opt.param_groups[1]["lr"] = frac * lr
        bufs = [RolloutBuffer() for _ in range(n_envs)]
        raw = []
        for _ in range(n_steps):
            raw.append(obs)
            x = torch.as_tensor(obs_rms.normalize(obs))
            with torch.no_grad():
                a, logp, v = model.act(x, gen)
            a = a.numpy()
            nxt, r, term, trunc, info = envs.step(to_env_action(a, low, high))
            ep_ret += r
            disc = disc * gamma + r
            ret_rms.update(disc)
            scale = np.sqrt(ret_rms.var + 1e-8) if normalize_reward else 1.0
            done = term | trunc
            if done.any():
                final = info.get("final_obs", nxt)
                with torch.no_grad():
                    last_v = model.value(torch.as_tensor(obs_rms.normalize(
                        np.stack([final[i] if done[i] else nxt[i] for i in range(n_envs)]))))
            for i in range(n_envs):
                bufs[i].add(obs=x[i].numpy(), action=a[i], logprob=logp[i].item(),
                            reward=np.clip(r[i] / scale, -10, 10), value=v[i].item(),
                            terminated=bool(term[i]))
                if done[i]:
                    bufs[i].end_episode(last_v[i].item())
                    returns.append(float(ep_ret[i]))
                    ep_ret[i] = 0.0
                    disc[i] = 0.0
            obs = nxt
        obs_rms.update(np.concatenate(raw))
        with torch.no_grad():
            last = model.value(torch.as_tensor(obs_rms.normalize(obs))).numpy()
        for i in range(n_envs):
            if len(bufs[i]) and not bufs[i].data["ends"][-1]:
                bufs[i].end_episode(float(last[i]))
        parts = [b.batch(cfg) for b in bufs if len(b)]
        batch = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        ppo_update([model], opt, [batch], cfg, gen)
    envs.close()
    return returns
