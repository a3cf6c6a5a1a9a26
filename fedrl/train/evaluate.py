"""Evaluation of a trained defender against the scripted baselines, on held-out seeds.

The trained policy acts deterministically (its mean action, clipped to the box and mapped onto
the physical bounds) through :class:`TrainedPolicy`, which implements the scripted policies'
interface (:mod:`fedrl.env.policies`), so every policy runs the same episodes (same seeds, the
run's environment and calibration) and is summarised by the same code. The JSON keys
(:func:`evaluate`) are a documented contract: ``policies`` -> ``trained`` (the mean action),
``trained_moving`` (its D-FACTS set-points drawn from the policy, the rest at the mean),
``zero``, ``random``, ``max_mtd``, ``eta_rule``, each with ``mean_reward``, ``step_recall``,
``stealthy_burst_recall``, ``sparse_burst_recall``, ``precision``, ``mean_fpr``, ``eta_q``,
``delta_cost_pct``, ``shed_mwh`` (per episode), ``islanding`` (``tab:island_real``) and ``per_mg``.
"""

from __future__ import annotations

import numpy as np
import torch

from fedrl.agent.networks import ActorCritic, to_env_action
from fedrl.agent.normalizer import RunningMeanStd
from fedrl.env.policies import make_policy, run_episodes, summarize
from fedrl.train.config import TrainConfig

BASELINES = ("zero", "random", "max_mtd", "eta_rule")
EVAL_SEED = 1_000_003          # held out: training episodes use seeds drawn from the run seed


class TrainedPolicy:
    """The deployed defender: every MG's model and private normaliser; its mean action, or
    (``deterministic=False``) its D-FACTS set-points drawn from the policy (from ``seed``) and
    the rest at the mean: moving-target defence is a randomised defence, and the spread the
    policy learned over the D-FACTS set-points is what makes the target move (its mean alone
    is a static perturbation of the network, or none)."""

    def __init__(self, models: list[ActorCritic], normalizers: list[RunningMeanStd],
                 agents: list[str], bounds: dict, *, deterministic: bool = True,
                 seed: int = 0, sampled: dict | None = None) -> None:
        self.models = models
        self.normalizers = normalizers
        self.agents = agents
        self.bounds = {a: (np.asarray(lo, float), np.asarray(hi, float))
                       for a, (lo, hi) in bounds.items()}
        self.deterministic = deterministic
        # which action entries are sampled when not deterministic (default: all)
        self.sampled = sampled
        self.generator = torch.Generator().manual_seed(seed)
        self.__name__ = "trained" if deterministic else "trained_moving"

    @classmethod
    def from_final(cls, state: dict, *, deterministic: bool = True, seed: int = 0,
                   sample: str = "dfacts") -> TrainedPolicy:
        """``sample``: with ``deterministic=False``, ``dfacts`` draws the D-FACTS set-points
        from the policy and takes the mean of the rest; ``all`` draws every entry."""
        cfg = TrainConfig.from_dict(state["config"])
        crit = len(state["agents"]) if cfg.critic == "central" else 1
        models, norms = [], []
        for a, ms, ns in zip(state["agents"], state["models"], state["obs_rms"]):
            lo, _ = state["bounds"][a]
            m = ActorCritic(state["obs_dim"], len(lo), hidden=cfg.hidden, embed=cfg.embed,
                            head_hidden=cfg.head_hidden, critic_inputs=crit)
            m.load_state_dict(ms)
            m.eval()
            rms = RunningMeanStd((state["obs_dim"],))
            rms.load_state_dict(ns)
            models.append(m)
            norms.append(rms)
        sampled = None
        if sample == "dfacts":
            sampled = {a: slice(*sl) for a, sl in zip(state["agents"], state["dfacts_slices"])}
        return cls(models, norms, state["agents"], state["bounds"],
                   deterministic=deterministic, seed=seed, sampled=sampled)

    def __call__(self, env, obs: dict, infos: dict) -> dict:
        out = {}
        with torch.no_grad():
            for a, m, rms in zip(self.agents, self.models, self.normalizers):
                if a not in env.agents:
                    continue
                x = torch.as_tensor(rms.normalize(obs[a]))[None, :]
                dist = m.actor(m.encoder(x))
                u = dist.mean[0].clone()
                if not self.deterministic:
                    noise = dist.stddev[0] * torch.randn(u.shape, generator=self.generator)
                    if self.sampled is None:
                        u = u + noise
                    else:
                        sl = self.sampled[a]
                        u[sl] = u[sl] + noise[sl]
                lo, hi = self.bounds[a]
                out[a] = to_env_action(u.numpy(), lo, hi)
        return out


def _policy_summary(log: list[dict], env, episodes: int) -> dict:
    agents = list(env.possible_agents)
    s = summarize(log, agents, env.cluster.dt_h)
    out = {}
    for who in agents + ["mean"]:
        m = s[who]
        ref = [r["mg"][a]["reference_cost"] for r in log
               for a in (agents if who == "mean" else [who])]
        ref_mean = float(np.nanmean(ref))
        row = {k: v for k, v in m.items() if isinstance(v, (int, float, dict))}
        row["mean_fpr"] = m["fpr"]
        row["delta_cost_pct"] = 100.0 * m["mean_delta_cost"] / ref_mean if ref_mean else 0.0
        row["shed_mwh"] = m["shed_mwh"] / episodes
        out[who] = row
    return out


def evaluate(final_state: dict, *, episodes: int = 10, seed: int = EVAL_SEED,
             baselines: tuple[str, ...] = BASELINES, progress=None) -> dict:
    """Every policy over the same ``episodes`` held-out episodes (see the module docstring)."""
    from fedrl.env import make_env

    cfg = TrainConfig.from_dict(final_state["config"])
    env = make_env(cfg.preset, seed=cfg.seed, calibration=final_state["calibration"],
                   **cfg.env)
    policies = {"trained": TrainedPolicy.from_final(final_state),
                "trained_moving": TrainedPolicy.from_final(final_state, deterministic=False,
                                                           seed=seed)}
    for b in baselines:
        policies[b] = make_policy(b, seed)
    out = {"episodes": episodes, "seed": seed, "preset": cfg.preset, "mode": cfg.mode,
           "policies": {}}
    for name, pol in policies.items():
        env.reset_islanding_statistics()
        log = run_episodes(env, pol, episodes, seed=seed)
        summ = _policy_summary(log, env, episodes)
        entry = dict(summ["mean"])
        entry["per_mg"] = {a: summ[a] for a in env.possible_agents}
        entry["islanding"] = env.islanding_statistics()
        out["policies"][name] = entry
        if progress is not None:
            progress(name)
    return out
