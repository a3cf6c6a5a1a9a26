"""Evaluation of a trained defender against the scripted baselines, on held-out seeds.

The trained policy acts deterministically (its mean action, clipped to the box and mapped onto
the physical bounds) through :class:`TrainedPolicy`, which implements the scripted policies'
interface (:mod:`fedrl.env.policies`), so every policy runs the same episodes (same seeds, the
run's environment and calibration) and is summarised by the same code. The JSON keys
(:func:`evaluate`) are a documented contract: ``policies`` -> ``trained``, ``zero``, ``random``,
``max_mtd``, ``eta_rule``, each with ``mean_reward``, ``step_recall``, ``stealthy_burst_recall``,
``sparse_burst_recall``, ``precision``, ``mean_fpr``, ``eta_q``, ``delta_cost_pct``,
``shed_mwh`` (per episode), ``islanding`` (``tab:island_real``) and ``per_mg``.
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
    """The deployed defender: every MG's model and private normaliser, mean actions."""

    def __init__(self, models: list[ActorCritic], normalizers: list[RunningMeanStd],
                 agents: list[str], bounds: dict) -> None:
        self.models = models
        self.normalizers = normalizers
        self.agents = agents
        self.bounds = {a: (np.asarray(lo, float), np.asarray(hi, float))
                       for a, (lo, hi) in bounds.items()}
        self.__name__ = "trained"

    @classmethod
    def from_final(cls, state: dict) -> TrainedPolicy:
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
        return cls(models, norms, state["agents"], state["bounds"])

    def __call__(self, env, obs: dict, infos: dict) -> dict:
        out = {}
        with torch.no_grad():
            for a, m, rms in zip(self.agents, self.models, self.normalizers):
                if a not in env.agents:
                    continue
                x = torch.as_tensor(rms.normalize(obs[a]))[None, :]
                mean = m.actor(m.encoder(x)).mean[0].numpy()
                lo, hi = self.bounds[a]
                out[a] = to_env_action(mean, lo, hi)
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
    policies = {"trained": TrainedPolicy.from_final(final_state)}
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
