"""Evaluation of a trained defender against the scripted baselines, on held-out seeds.

The trained policy acts deterministically (its mean action, clipped to the box and mapped onto
the physical bounds) through :class:`TrainedPolicy`, which implements the scripted policies'
interface (:mod:`fedrl.env.policies`), so every policy runs the same episodes (same seeds, the
run's environment and calibration) and is summarised by the same code. The JSON keys
(:func:`evaluate`) are a documented contract: ``policies`` -> ``trained`` (the mean action),
``trained_sampled`` (a draw from the policy PPO trained),
``zero``, ``random``, ``max_mtd``, ``eta_rule``, each with ``mean_reward``, ``step_recall``,
``stealthy_burst_recall``, ``sparse_burst_recall``, ``precision``, ``mean_fpr``, ``eta_q``,
``delta_cost_pct``, ``shed_mwh`` (per episode), ``certified_pd`` (the chi-squared test's
exact detection probability of a stealthy step under the chosen MTD, averaged),
``islanding`` (``tab:island_real``) and ``per_mg``.

Ablations (``brfed evaluate --ablations``; :data:`ABLATIONS`) take the learned mean action apart
to show where the defender gains or loses against ``max_mtd``: ``trained_full_mtd`` (every
D-FACTS amplitude at 1, the battery, tie and islanding entries as learned),
``trained_no_island`` (as learned, but never asking to island) and ``trained_mtd_only`` (the
learned amplitude, nothing else: no battery or tie request, connected). They run the same
episodes and draw the same D-FACTS directions as ``trained`` (``trained_full_mtd`` the very
set-points of ``max_mtd``), so their differences are paired; the states still diverge in
closed loop. Every policy also counts its stealthy bursts (``stealthy_bursts``), those it
missed (``stealthy_bursts_missed``) and those of them during which the microgrid was islanded
at some step (``stealthy_bursts_missed_islanded``), per MG and summed in ``mean``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from fedrl.agent.networks import ActionMap, ActorCritic, deterministic_action, sample_action
from fedrl.agent.normalizer import RunningMeanStd
from fedrl.agent.vector import VectorCluster
from fedrl.env.policies import make_policy, run_episodes, summarize
from fedrl.train.config import TrainConfig

BASELINES = ("zero", "random", "max_mtd", "eta_rule")
EVAL_SEED = 1_000_003          # held out: training episodes use seeds drawn from the run seed
ABLATIONS = ("trained_full_mtd", "trained_no_island", "trained_mtd_only")
TRAINED_VARIANTS = ("trained", "trained_sampled", *ABLATIONS)     # in the order they run


def check_variants(config: dict, trained: Sequence[str]) -> tuple[str, ...]:
    """``trained`` (learned variants of :data:`TRAINED_VARIANTS`) checked against the run's
    ``config``, in running order: ValueError for an unknown name or for an ablation of a run
    without the amplitude action map (the ablations override its amplitude entries)."""
    if isinstance(trained, str):
        raise TypeError("trained must be a tuple of variant names, not a string")
    unknown = set(trained) - set(TRAINED_VARIANTS)
    if unknown:
        raise ValueError(f"unknown trained variants {sorted(unknown)}")
    action = TrainConfig.from_dict(config).mtd_action
    if set(trained) & set(ABLATIONS) and action != "amplitude":
        raise ValueError(f"the ablations need a run trained with the amplitude action map "
                         f"(mtd_action = 'amplitude', the default); this run has "
                         f"mtd_action = {action!r}")
    return tuple(t for t in TRAINED_VARIANTS if t in trained)


class TrainedPolicy:
    """The deployed defender: every MG's model, private normaliser and action map; its mean
    action (``deterministic``) or a draw from the policy PPO trained (from ``seed``). With the
    default amplitude map (:class:`fedrl.agent.networks.ActionMap`) the D-FACTS directions are
    drawn by the actuator in both cases: the mean policy fixes how far each device moves, not
    which way, so the target still moves. ``ablation`` (one of :data:`ABLATIONS`, with the
    mean action and the amplitude map) overrides part of the action as the module docstring
    says."""

    def __init__(self, models: list[ActorCritic], normalizers: list[RunningMeanStd],
                 agents: list[str], action_maps: list[ActionMap], *,
                 deterministic: bool = True, seed: int = 0, ablation: str | None = None) -> None:
        if ablation is not None:
            if ablation not in ABLATIONS:
                raise ValueError(f"unknown ablation {ablation!r}; choose from "
                                 f"{', '.join(ABLATIONS)}")
            if not deterministic or any(m.amplitude is None for m in action_maps):
                raise ValueError("the ablations take apart the mean action of a run trained "
                                 "with the amplitude map (mtd_action = 'amplitude')")
        self.models = models
        self.normalizers = normalizers
        self.agents = agents
        self.action_maps = action_maps
        self.deterministic = deterministic
        self.ablation = ablation
        self.generator = torch.Generator().manual_seed(seed)
        self.coins = np.random.default_rng(seed)
        self.__name__ = ablation or ("trained" if deterministic else "trained_sampled")

    @classmethod
    def from_final(cls, state: dict, *, deterministic: bool = True,
                   seed: int = 0, ablation: str | None = None) -> TrainedPolicy:
        cfg = TrainConfig.from_dict(state["config"])
        crit = len(state["agents"]) if cfg.critic == "central" else 1
        models, norms, maps = [], [], []
        for a, ms, ns, sl in zip(state["agents"], state["models"], state["obs_rms"],
                                 state["dfacts_slices"]):
            lo, hi = (np.asarray(v, float) for v in state["bounds"][a])
            amap = ActionMap(lo, hi, slice(*sl) if cfg.mtd_action == "amplitude" else None,
                             shared=cfg.mtd_shared)
            m = ActorCritic(state["obs_dim"], amap.size, hidden=cfg.hidden, embed=cfg.embed,
                            head_hidden=cfg.head_hidden, critic_inputs=crit,
                            beta=amap.mtd if cfg.mtd_dist == "beta" else None)
            m.load_state_dict(ms)
            m.eval()
            rms = RunningMeanStd((state["obs_dim"],))
            rms.load_state_dict(ns)
            models.append(m)
            norms.append(rms)
            maps.append(amap)
        return cls(models, norms, state["agents"], maps, deterministic=deterministic,
                   seed=seed, ablation=ablation)

    def __call__(self, env, obs: dict, infos: dict) -> dict:
        out = {}
        with torch.no_grad():
            for a, m, rms, amap in zip(self.agents, self.models, self.normalizers,
                                       self.action_maps):
                if a not in env.agents:
                    continue
                x = torch.as_tensor(rms.normalize(obs[a]))[None, :]
                dist = m.actor(m.encoder(x))
                if self.deterministic:
                    u = deterministic_action(dist)[0]
                else:
                    u = sample_action(dist, torch.randn((1, amap.size),
                                                        generator=self.generator))[0]
                u = u.numpy()
                if self.ablation == "trained_full_mtd":
                    u = u.copy()
                    u[amap.mtd] = 1.0
                act = amap.to_env(u, self.coins)
                if self.ablation == "trained_no_island":
                    act[-1] = 0.0                       # alpha_iso: never ask to island
                elif self.ablation == "trained_mtd_only":
                    keep = act[amap.amplitude].copy()
                    act[:] = 0.0                        # no battery or tie request, connected
                    act[amap.amplitude] = keep
                out[a] = act
        return out


def _policy_summary(log: list[dict], env, episodes: int) -> dict:
    agents = list(env.possible_agents)
    s = summarize(log, agents, env.cluster.dt_h)
    out = {}
    # the residual test's exact detection probability of each stealthy step under the
    # D-FACTS set-points the policy chose (chi-squared law of the residual; the audit)
    pds = {a: env.certified_pd(a, [r["mg"][a]["attack"]["residual_rise"] for r in log
                                   if r["mg"][a]["attack"]["kind"] == "stealthy"])
           for a in agents}
    missed = {a: _stealthy_bursts(log, a) for a in agents}
    for who in agents + ["mean"]:
        m = s[who]
        ref = [r["mg"][a]["reference_cost"] for r in log
               for a in (agents if who == "mean" else [who])]
        ref_mean = float(np.nanmean(ref))
        row = {k: v for k, v in m.items() if isinstance(v, (int, float, dict))}
        row["mean_fpr"] = m["fpr"]
        row["delta_cost_pct"] = 100.0 * m["mean_delta_cost"] / ref_mean if ref_mean else 0.0
        row["shed_mwh"] = m["shed_mwh"] / episodes
        pd = np.concatenate([pds[a] for a in (agents if who == "mean" else [who])])
        row["certified_pd"] = float(pd.mean()) if pd.size else float("nan")
        counts = [missed[a] for a in (agents if who == "mean" else [who])]
        row.update({k: sum(c[k] for c in counts) for k in counts[0]})
        out[who] = row
    return out


def _stealthy_bursts(log: list[dict], agent: str) -> dict[str, int]:
    """``agent``'s stealthy bursts in ``log``, those the detector never flagged, and those of
    them during which the microgrid was islanded at some step (islanding contains an attack on
    the tie without detecting it)."""
    bursts: dict[tuple[int, int], list[bool]] = {}
    for r in log:
        x = r["mg"][agent]
        if x["attack"]["active"] and x["attack"]["kind"] == "stealthy":
            b = bursts.setdefault((r["episode"], x["attack"]["burst_id"]), [False, False])
            b[0] = b[0] or bool(x["detector"]["flag"])
            b[1] = b[1] or bool(x["islanded"])
    return {"stealthy_bursts": len(bursts),
            "stealthy_bursts_missed": sum(not caught for caught, _ in bursts.values()),
            "stealthy_bursts_missed_islanded": sum(not caught and isl
                                                   for caught, isl in bursts.values())}


def _evaluate_policies(env, final_state: dict, names: Sequence[str], episodes: int,
                       seed: int) -> dict[str, dict]:
    """The policies ``names`` (``trained``, ``trained_sampled``, an ablation or a baseline),
    one after the other, over the same held-out episodes of ``env``: each policy's entry of
    :func:`evaluate`. A :meth:`fedrl.agent.vector.VectorCluster.run` function: a policy's
    figures do not depend on what ran in ``env`` before it (every episode starts from
    ``env.reset(seed)``, the islanding statistics are reset), so any split of the policies
    over processes gives the same numbers."""
    out = {}
    for name in names:
        if name in ("trained", "trained_sampled"):
            pol = TrainedPolicy.from_final(final_state, deterministic=name == "trained",
                                           seed=seed)
        elif name in ABLATIONS:
            pol = TrainedPolicy.from_final(final_state, seed=seed, ablation=name)
        else:
            pol = make_policy(name, seed)
        env.reset_islanding_statistics()
        log = run_episodes(env, pol, episodes, seed=seed)
        summ = _policy_summary(log, env, episodes)
        entry = dict(summ["mean"])
        entry["per_mg"] = {a: summ[a] for a in env.possible_agents}
        entry["islanding"] = env.islanding_statistics()
        out[name] = entry
    return out


def evaluate(final_state: dict, *, episodes: int = 10, seed: int = EVAL_SEED,
             baselines: tuple[str, ...] = BASELINES, progress=None,
             trained: tuple[str, ...] = ("trained", "trained_sampled"),
             env_overrides: dict | None = None, recalibrate: bool = False,
             workers: int = 1) -> dict:
    """Every policy over the same ``episodes`` held-out episodes (see the module docstring).

    ``trained`` picks the learned variants to run (``trained``, ``trained_sampled`` and the
    :data:`ABLATIONS`, run in that order); ``env_overrides`` changes the environment
    the run was trained in (a sensitivity study); ``recalibrate`` fits the detector again in that
    environment instead of using the run's calibration (as an operator would for new meters).
    ``workers`` > 1 evaluates that many policies at a time in worker processes (the same
    numbers; ``brfed train`` and ``brfed evaluate`` use one per core)."""
    from fedrl.env import make_env

    cfg = TrainConfig.from_dict(final_state["config"])
    env_kwargs = {"preset": cfg.preset, "seed": cfg.seed,
                  "calibration": None if recalibrate else final_state["calibration"],
                  **cfg.env, **(env_overrides or {})}
    names = [*check_variants(final_state["config"], trained), *baselines]
    out = {"episodes": episodes, "seed": seed, "preset": cfg.preset, "mode": cfg.mode,
           "env_overrides": dict(env_overrides or {}), "policies": {}}
    workers = max(1, min(int(workers), len(names)))
    if workers == 1:
        env = make_env(**env_kwargs)
        for name in names:
            out["policies"].update(_evaluate_policies(env, final_state, [name], episodes, seed))
            if progress is not None:
                progress(name)
        return out
    if recalibrate:                      # calibrated once here, not once in every worker
        probe = make_env(**env_kwargs)
        probe.reset(seed=cfg.seed)
        env_kwargs["calibration"] = probe.calibration_state()
    with VectorCluster(env_kwargs, workers) as vec:
        for k in range(0, len(names), workers):     # a policy per worker at a time
            batch = [names[k + j:k + j + 1] for j in range(workers)]
            for part in vec.run(_evaluate_policies,
                                [(final_state, b, episodes, seed) for b in batch]):
                out["policies"].update(part)
                if progress is not None:
                    for name in part:
                        progress(name)
    return out
