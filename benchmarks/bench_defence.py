"""Does the defence change the outcome? Scripted policies on both presets, before any learning.

    python benchmarks/bench_defence.py --json benchmarks/results/bench_defence.json
           [--presets ieee30,ieee118] [--seeds 3] [--episodes 6]

For every preset and seed the environment is calibrated once, then every scripted policy of
:mod:`fedrl.env.policies` runs ``--episodes`` episodes under attack, and the same actions are
replayed in a counterfactual environment with the same calibration and no attacks (same seeds:
the loads and the measurement noise are identical, only the attack is gone). Written per
preset: each policy's figures per MG and their mean, as mean and std over the seeds
(``policies``), and the checks the defence issue asks for (``checks``, each with the numbers
behind it):

* ``no_mtd_stealthy_step_recall``: with no MTD the full detector flags at most 5 % of the
  stealthy steps, and every test fires on them at about its clean false-alarm rate
  (``stealth``: per test, its rate on stealthy steps against its rate in the counterfactual);
* ``undetected_attack_damage``: those undetected bursts cost money (``attack_damage``, $/h per
  attacked step and the step after, against the counterfactual);
* ``max_mtd_stealthy_burst_recall``: maximal random D-FACTS changes every step catch >= 90 % of
  stealthy bursts, and the empirical step and burst recall agree with the theory within 5
  points (``theory``: per stealthy step the residual test's detection probability
  ``ncx2.sf(threshold, m - n, lambda)`` for the step's actual configuration and attack vector,
  combined with the other tests' clean voting rate; ``audit_agreement``: the same lambda
  recomputed by ``detection.run_audit`` on sampled steps);
* ``islanding_cuts_damage`` / ``islanding_without_attack_only_costs``;
* ``mtd_is_not_free``: always-maximal MTD costs more than no MTD on clean operation;
* ``baselines``: the mean reward of zero, max_mtd, random and eta_rule (what a learned defender
  has to beat).

``stealth_sweep`` (first seed): per-test fire rates of the stealthy attack at no MTD for several
``attack_tau`` and tie-falsification sizes: the attacker's stealth budget, and why the presets
use 15 % and 0.5-1 tie (ieee30), 5 % and 0.25-0.5 tie (ieee118). A bar chart of rewards,
recalls and damage per policy is written beside the JSON.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine, quiet, write  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from detection import detection_probability, run_audit  # noqa: E402
from fedrl.env import make_env  # noqa: E402
from fedrl.env.policies import POLICIES, make_policy, run_episodes, summarize  # noqa: E402
from gridopt import idx  # noqa: E402

TESTS = ("magnitude", "mahalanobis", "autoencoder", "cusum", "chi2")


def _fire_rates(log: list[dict], agent: str, kind: str | None) -> dict:
    """Per test, the fraction of steps (of an attack kind, or every step) it fired on."""
    rows = [r["mg"][agent] for r in log
            if kind is None or r["mg"][agent]["attack"]["kind"] == kind]
    if not rows:
        return {t: float("nan") for t in TESTS} | {"n": 0}
    out = {t: float(np.mean([x["detector"]["votes"][t] for x in rows])) for t in TESTS}
    out["flag"] = float(np.mean([x["detector"]["flag"] for x in rows]))
    out["n"] = len(rows)
    return out


def _theory(env, log: list[dict], clean_log: list[dict]) -> dict:
    """Per MG: mean theoretical vs empirical stealthy step and burst detection."""
    out = {}
    for m in env.mgs:
        a = m.mg.name
        thr = m.detector.thresholds["chi2"]
        dof = m.meter.m - m.meter.n
        # the four other tests' clean voting rate (what adds to the residual test's own)
        others = [r["mg"][a]["detector"] for r in clean_log]
        vote = float(np.mean([sum(v["votes"][t] for t in TESTS if t != "chi2") >= 2
                              for v in others]))
        steps, bursts = [], {}
        for r in log:
            x = r["mg"][a]
            if x["attack"]["kind"] != "stealthy":
                continue
            p_chi = float(detection_probability(x["attack"]["residual_rise"], dof, thr))
            p = 1.0 - (1.0 - p_chi) * (1.0 - vote)
            steps.append((p_chi, p, x["detector"]["votes"]["chi2"], x["detector"]["flag"]))
            key = (r["episode"], x["attack"]["burst_id"])
            bursts.setdefault(key, []).append((p, x["detector"]["flag"]))
        if not steps:
            continue
        s = np.array(steps, float)
        b_theory = [1.0 - np.prod([1.0 - p for p, _ in v]) for v in bursts.values()]
        b_emp = [float(any(f for _, f in v)) for v in bursts.values()]
        out[a] = {"stealthy_steps": len(steps), "bursts": len(bursts),
                  "chi2_theory": float(s[:, 0].mean()), "chi2_empirical": float(s[:, 2].mean()),
                  "step_theory": float(s[:, 1].mean()), "step_empirical": float(s[:, 3].mean()),
                  "burst_theory": float(np.mean(b_theory)),
                  "burst_empirical": float(np.mean(b_emp)),
                  "chi2_threshold": thr, "chi2_ppf_99": float(chi2.ppf(0.99, dof)), "dof": dof,
                  "other_tests_clean_vote_rate": vote}
    return out


def _audit_agreement(env, log: list[dict], samples: int, rng: np.random.Generator) -> dict:
    """Recompute the residual rise of sampled stealthy, connected steps with run_audit."""
    cands = [(r, a) for r in log for a in env.possible_agents
             if r["mg"][a]["attack"]["kind"] == "stealthy" and not r["mg"][a]["islanded"]
             and r["mg"][a]["attack"]["residual_rise"] > 0]
    if not cands:
        return {"samples": 0}
    pick = rng.choice(len(cands), size=min(samples, len(cands)), replace=False)
    rel = []
    for i in pick:
        r, a = cands[int(i)]
        m = env.mgs[env.possible_agents.index(a)]
        x = r["mg"][a]
        case = m.net.case.copy()
        pd, qd = m.mg.loads(x["step"])
        case.bus[:, idx.PD], case.bus[:, idx.QD] = pd, qd
        dx = r["actions"][a][m.slices[0]]
        dfacts = {d.row - 1: float(v) for d, v in zip(m.mg.dfacts, dx)}
        out = run_audit(case, dfacts=dfacts, attack="load", tau=x["attack"]["gamma"],
                        tie_bus=m.mg.boundary_bus, tie_mw=x["attack"]["tie_mw"], trials=1,
                        sigma=m.meter.sigma)
        lam_audit = out["residual_rise"]["mean"]
        lam_env = x["attack"]["residual_rise"]
        rel.append(abs(lam_audit - lam_env) / max(lam_env, 1e-12))
    return {"samples": len(rel), "max_relative_difference": float(np.max(rel)),
            "median_relative_difference": float(np.median(rel))}


def run_seed(preset: str, seed: int, episodes: int) -> dict:
    t0 = time.perf_counter()
    env = make_env(preset, seed=seed)
    env.reset(seed=seed)
    calib = time.perf_counter() - t0
    clean = make_env(preset, seed=seed, p_atk=0.0, calibration=env.calibration_state())
    out = {"seed": seed, "calibration_s": calib, "policies": {}}
    agents = env.possible_agents
    logs = {}
    for name in POLICIES:
        log = run_episodes(env, make_policy(name, seed), episodes, seed=1000 * seed)
        cf = run_episodes(clean, None, episodes, seed=1000 * seed,
                          actions=[r["actions"] for r in log])
        logs[name] = (log, cf)
        s = summarize(log, agents, env.cluster.dt_h, cf)
        c = summarize(cf, agents, env.cluster.dt_h)
        for a in list(agents) + ["mean"]:
            s[a]["counterfactual_mean_reward"] = c[a]["mean_reward"]
            s[a]["counterfactual_mean_cost"] = c[a]["mean_cost"]
            s[a]["counterfactual_fpr"] = c[a]["fpr"]
        s["mean"]["shed_mwh_per_episode"] = s["mean"]["shed_mwh"] / episodes
        out["policies"][name] = s
    zero_log, zero_cf = logs["zero"]
    out["stealth"] = {a: {"stealthy_steps": _fire_rates(zero_log, a, "stealthy"),
                          "clean": _fire_rates(zero_cf, a, None)} for a in agents}
    out["theory"] = {name: _theory(env, logs[name][0], logs[name][1])
                     for name in ("zero", "max_mtd", "oracle_island_mtd")}
    out["audit_agreement"] = _audit_agreement(env, logs["max_mtd"][0], 12,
                                              np.random.default_rng(seed))
    out["wall_s"] = time.perf_counter() - t0
    return out


def stealth_sweep(preset: str, seed: int, episodes: int, taus: list[float],
                  ties: list[float]) -> dict:
    """Per-test fire rates on stealthy steps at no MTD (mean and max over MGs, and the clean
    rates beside them): ``attack_tau`` swept with no tie falsification, then the tie
    falsification (``x`` = ``U(x/2, x)`` of a tie's capacity) swept at the preset's tau."""
    base = make_env(preset, seed=seed)
    base.reset(seed=seed)
    cal = base.calibration_state()
    clean = run_episodes(make_env(preset, seed=seed, p_atk=0.0, calibration=cal),
                         make_policy("zero"), episodes, seed=5000)
    out = {"clean": {t: float(np.mean([_fire_rates(clean, a, None)[t]
                                       for a in base.possible_agents]))
                     for t in TESTS + ("flag",)}, "attack_tau": {}, "tie_fraction": {}}
    plans = [("attack_tau", str(t), {"attack_tau": t, "tie_attack": (0.0, 0.0)})
             for t in taus]
    plans += [("tie_fraction", str(x), {"tie_attack": (x / 2, x)}) for x in ties]
    for group, key, over in plans:
        env = make_env(preset, seed=seed, calibration=cal, attack_kinds={"stealthy": 1.0},
                       **over)
        log = run_episodes(env, make_policy("zero"), episodes, seed=5000)
        rates = {a: _fire_rates(log, a, "stealthy") for a in env.possible_agents}
        entry = {t: float(np.mean([rates[a][t] for a in rates])) for t in TESTS + ("flag",)}
        entry["max_over_mgs"] = {t: float(np.max([rates[a][t] for a in rates]))
                                 for t in TESTS + ("flag",)}
        out[group][key] = entry
    return out


def aggregate(seeds: list[dict]) -> dict:
    """mean and std over seeds of every float figure, per policy and MG (and their mean)."""
    out = {}
    for name in POLICIES:
        out[name] = {}
        for a in seeds[0]["policies"][name]:
            figs = {}
            for k, v in seeds[0]["policies"][name][a].items():
                if isinstance(v, float):
                    vals = np.array([s["policies"][name][a][k] for s in seeds], float)
                    figs[k] = {"mean": float(np.nanmean(vals)), "std": float(np.nanstd(vals))}
            out[name][a] = figs
    return out


def checks(agg: dict, seeds: list[dict]) -> dict:
    def m(policy, fig, who="mean"):
        return agg[policy][who][fig]["mean"]

    agents = [a for a in agg["zero"] if a != "mean"]
    theory = [s["theory"]["max_mtd"] for s in seeds]
    step_gap = max(abs(t[a]["step_empirical"] - t[a]["step_theory"]) for t in theory for a in t)
    burst_gap = max(abs(t[a]["burst_empirical"] - t[a]["burst_theory"])
                    for t in theory for a in t)
    stealth = [s["stealth"] for s in seeds]
    excess = {t: max(st[a]["stealthy_steps"][t] - st[a]["clean"][t] for st in stealth
                     for a in st) for t in TESTS}
    return {
        "no_mtd_stealthy_step_recall": {
            "mean": m("zero", "stealthy_step_recall"),
            "max_per_mg": max(m("zero", "stealthy_step_recall", a) for a in agents),
            "target": "<= 0.05",
            "pass": max(m("zero", "stealthy_step_recall", a) for a in agents) <= 0.05,
            "largest_excess_over_clean_rate_per_test": excess},
        "undetected_attack_damage": {
            "zero_policy_damage_per_attacked_step": m("zero", "attack_damage"),
            "zero_policy_mean_cost": m("zero", "mean_cost"),
            "pass": m("zero", "attack_damage") > 0},
        "max_mtd_stealthy_burst_recall": {
            "mean": m("max_mtd", "stealthy_burst_recall"),
            "min_per_mg": min(m("max_mtd", "stealthy_burst_recall", a) for a in agents),
            "stealthy_step_recall": m("max_mtd", "stealthy_step_recall"),
            "largest_step_gap_to_theory": step_gap, "largest_burst_gap_to_theory": burst_gap,
            "target": ">= 0.9 and within 0.05 of the theory",
            "pass": min(m("max_mtd", "stealthy_burst_recall", a) for a in agents) >= 0.9
            and step_gap <= 0.05 and burst_gap <= 0.05},
        "islanding_cuts_damage": {
            "never_islands": m("zero", "attack_damage"),
            "oracle_islands": m("oracle_island", "attack_damage"),
            "with_mtd_never": m("max_mtd", "attack_damage"),
            "with_mtd_oracle": m("oracle_island_mtd", "attack_damage"),
            "pass": m("oracle_island", "attack_damage") < m("zero", "attack_damage")
            and m("oracle_island_mtd", "attack_damage") < m("max_mtd", "attack_damage")},
        "islanding_without_attack_only_costs": {
            "island_always_clean_reward": m("island_always", "counterfactual_mean_reward"),
            "zero_clean_reward": m("zero", "counterfactual_mean_reward"),
            "island_always_clean_cost": m("island_always", "counterfactual_mean_cost"),
            "zero_clean_cost": m("zero", "counterfactual_mean_cost"),
            "pass": m("island_always", "counterfactual_mean_reward")
            < m("zero", "counterfactual_mean_reward")},
        "mtd_is_not_free": {
            "max_mtd_clean_reward": m("max_mtd", "counterfactual_mean_reward"),
            "zero_clean_reward": m("zero", "counterfactual_mean_reward"),
            "max_mtd_clean_cost": m("max_mtd", "counterfactual_mean_cost"),
            "zero_clean_cost": m("zero", "counterfactual_mean_cost"),
            "pass": m("max_mtd", "counterfactual_mean_reward")
            < m("zero", "counterfactual_mean_reward")},
        "baselines": {p: {"mean_reward": m(p, "mean_reward"),
                          "stealthy_burst_recall": m(p, "stealthy_burst_recall"),
                          "fpr": m(p, "fpr")} for p in ("zero", "max_mtd", "random",
                                                          "eta_rule")},
    }


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    presets = list(results["presets"])
    figs = [("mean_reward", "mean reward"), ("stealthy_burst_recall", "stealthy burst recall"),
            ("attack_damage", "attack damage ($/h per attacked step)"),
            ("counterfactual_mean_reward", "reward without attacks")]
    fig, axes = plt.subplots(len(presets), len(figs), figsize=(4.2 * len(figs),
                                                             3.2 * len(presets)),
                             squeeze=False, constrained_layout=True)
    for i, p in enumerate(presets):
        agg = results["presets"][p]["policies"]
        names = list(agg)
        for j, (key, label) in enumerate(figs):
            ax = axes[i, j]
            mean = [agg[n]["mean"][key]["mean"] for n in names]
            std = [agg[n]["mean"][key]["std"] for n in names]
            ax.bar(range(len(names)), mean, yerr=std, color="tab:blue", alpha=0.8)
            ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
            ax.set_title(f"{p}: {label}", fontsize=9)
            ax.axhline(0, color="k", lw=0.6)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file (a PNG beside it)")
    ap.add_argument("--presets", default="ieee30,ieee118")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=6, help="episodes per policy and seed")
    ap.add_argument("--sweep", default="0.05,0.1,0.15,0.2,0.3",
                    help="attack_tau values of the stealth sweep ('' skips it)")
    ap.add_argument("--tie-sweep", default="0.5,1.0,2.0",
                    help="tie falsification sizes of the stealth sweep (x: U(x/2, x) of a "
                         "tie's capacity)")
    args = ap.parse_args()
    quiet()
    results = {"benchmark": "defence", "machine": machine(), "episodes": args.episodes,
               "seeds": args.seeds, "presets": {}}
    for preset in args.presets.split(","):
        seeds = []
        for seed in range(args.seeds):
            print(f"{preset} seed {seed} ...", flush=True)
            seeds.append(run_seed(preset, seed, args.episodes))
        agg = aggregate(seeds)
        entry = {"policies": agg, "checks": checks(agg, seeds),
                 "per_seed": [{k: v for k, v in s.items() if k != "policies"} for s in seeds]}
        if args.sweep:
            entry["stealth_sweep"] = stealth_sweep(
                preset, 0, max(2, args.episodes // 2), [float(t) for t in args.sweep.split(",")],
                [float(t) for t in args.tie_sweep.split(",") if t])
        results["presets"][preset] = entry
    if args.json:
        plot(results, Path(args.json).with_suffix(".png"))
        results["plot"] = str(Path(args.json).with_suffix(".png"))
    write(args.json, results)


if __name__ == "__main__":
    main()
