"""Scripted policies for the cluster environment: the baselines a learned defender must beat,
and the oracles that show what each defence is worth.

A policy is a callable ``policy(env, obs, infos) -> {agent: action}`` (``infos`` are the
previous step's, empty at the start of an episode); :func:`make_policy` builds one by name:

``zero``        no action: D-FACTS at x0, no BES or tie request, never islands (no MTD).
``max_mtd``     every D-FACTS device at +-dx_max with random signs every step (always-maximal
                MTD), nothing else.
``random``      uniform over each action space (islands whenever ``alpha_iso > tau_iso``).
``eta_rule``    the operator's rule of thumb: maximal random MTD while the previous step's
                anomaly score ``eta`` exceeds ``eta_mtd`` and islanding while it exceeds
                ``eta_iso``; nothing otherwise.
``oracle_island``  islands exactly while a burst is on (it reads the attack schedule: an
                upper bound, no defender can), no MTD; ``oracle_island_mtd`` adds maximal MTD.
``island_always``  islands every step (what islanding costs with or without attacks).

:func:`run_episodes` steps an environment with a policy and returns the per-step log that
:func:`summarize` turns into the per-MG figures of the defence benchmark and ``brfed
simulate``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from detection import detection_metrics

Policy = Callable[..., dict]
POLICIES = ("zero", "max_mtd", "random", "eta_rule", "oracle_island", "oracle_island_mtd",
            "island_always")


def _zeros(env) -> dict:
    return {a: np.zeros(env.action_space(a).shape) for a in env.agents}


def make_policy(name: str, seed: int = 0, *, eta_mtd: float = 0.2,
                eta_iso: float = 0.5) -> Policy:
    """The scripted policy ``name`` (see the module docstring)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")
    rng = np.random.default_rng(seed)

    def policy(env, obs: dict, infos: dict) -> dict:
        acts = _zeros(env)
        if name == "zero":
            return acts
        if name == "random":
            return {a: rng.uniform(env.action_space(a).low, env.action_space(a).high)
                    for a in env.agents}
        preview = env.attack_preview() if name.startswith("oracle") else {}
        for m in env.mgs:
            a = m.mg.name
            if a not in acts:
                continue
            sd, _, _, ia = m.slices
            eta = float(infos.get(a, {}).get("detector", {}).get("score", 0.0))
            if name in ("max_mtd", "oracle_island_mtd") or (name == "eta_rule"
                                                             and eta > eta_mtd):
                acts[a][sd] = m.full_mtd(rng)
            if ((name.startswith("oracle") and preview[a]) or name == "island_always"
                    or (name == "eta_rule" and eta > eta_iso)):
                acts[a][ia] = 1.0
        return acts

    policy.__name__ = name
    return policy


def run_episodes(env, policy: Policy, episodes: int, seed: int = 0,
                 actions: list[dict] | None = None) -> list[dict]:
    """Run ``episodes`` full episodes from ``env.reset(seed=seed + e)``; returns one record per
    step: ``{"episode", "step", "actions", "reward", "mg": infos}``. With ``actions`` (the
    ``actions`` of an earlier log, in order) those are replayed instead of asking the policy:
    the same decisions in a counterfactual environment (attacks switched off, say)."""
    log: list[dict] = []
    t = 0
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        infos: dict = {}
        while env.agents:
            acts = actions[t] if actions is not None else policy(env, obs, infos)
            obs, rew, _, _, infos = env.step(acts)
            log.append({"episode": e, "step": infos[next(iter(infos))]["step"],
                        "actions": {a: np.asarray(v, float).copy() for a, v in acts.items()},
                        "reward": rew, "mg": infos})
            t += 1
    return log


def summarize(log: list[dict], agents: list[str], dt_h: float,
              counterfactual: list[dict] | None = None) -> dict:
    """Per MG and their mean: detection metrics (step and burst recall by kind, precision,
    FPR, ``eta_q``), mean reward, mean cost increment, imbalance, shed energy, islanded
    fraction and MTD effort. With ``counterfactual`` (the same actions replayed without
    attacks) also the attack damage: the mean cost added on attacked steps (and the step
    after each, when the mis-scheduled import is paid)."""
    out: dict = {}
    for a in agents:
        rows = [r["mg"][a] for r in log]
        m = detection_metrics([x["attack"]["active"] for x in rows],
                              [x["detector"]["flag"] for x in rows],
                              [x["attack"]["burst_id"] + 1000 * r["episode"]
                               if x["attack"]["active"] else -1 for x, r in zip(rows, log)],
                              [x["attack"]["kind"] for x in rows])
        stl = m["by_kind"].get("stealthy", {})
        spr = m["by_kind"].get("sparse", {})
        rec = {"mean_reward": float(np.mean([r["reward"][a] for r in log])),
               "step_recall": m["recall"], "burst_recall": m["burst_recall"],
               "stealthy_step_recall": stl.get("recall", float("nan")),
               "stealthy_burst_recall": stl.get("burst_recall", float("nan")),
               "sparse_step_recall": spr.get("recall", float("nan")),
               "sparse_burst_recall": spr.get("burst_recall", float("nan")),
               "precision": m["precision"], "fpr": m["fpr"], "eta_q": m["eta_q"],
               "confusion": {k: m[k] for k in ("tp", "fp", "fn", "tn")},
               "mean_cost": float(np.mean([x["cost"] for x in rows])),
               "mean_delta_cost": float(np.mean([x["delta_cost"] for x in rows])),
               "mean_abs_imbalance_mw": float(np.mean([abs(x["imbalance_mw"]) for x in rows])),
               "shed_mwh": float(np.sum([x["shed_mw"] for x in rows]) * dt_h),
               "islanded_fraction": float(np.mean([x["islanded"] for x in rows])),
               "mtd_effort": float(np.mean([x["mtd_effort"] for x in rows])),
               "clean_mean_reward": _mean([r["reward"][a] for r, x in zip(log, rows)
                                           if not x["attack"]["active"]]),
               "clean_mean_cost": _mean([x["cost"] for x in rows
                                         if not x["attack"]["active"]])}
        if counterfactual is not None:
            cf = [r["mg"][a] for r in counterfactual]
            hit = np.array([x["attack"]["active"] for x in rows])
            after = np.r_[False, hit[:-1]] & ~hit            # the step a burst's bill arrives
            extra = np.array([x["cost"] - y["cost"] for x, y in zip(rows, cf)])
            rec["attack_damage"] = _mean(extra[hit | after].tolist())
            rec["attack_damage_per_burst_step"] = float(extra[hit | after].sum() / hit.sum()) \
                if hit.any() else float("nan")
            rec["attack_reward_loss"] = _mean([y - x for x, y in zip(
                [r["reward"][a] for r in log], [r["reward"][a] for r in counterfactual])])
        out[a] = rec
    keys = [k for k, v in out[agents[0]].items() if isinstance(v, float)]
    out["mean"] = {k: float(np.nanmean([out[a][k] for a in agents])) for k in keys}
    # the cluster's confusion matrix: every MG's steps counted together
    out["mean"]["confusion"] = {k: int(sum(out[a]["confusion"][k] for a in agents))
                                for k in ("tp", "fp", "fn", "tn")}
    return out


def _mean(vals: list[float]) -> float:
    return float(np.mean(vals)) if len(vals) else float("nan")
