"""Does the defender learn? Paper-scale training (R = 100 rounds, 4 MGs, K = 48) with the
defaults, at several seeds, each evaluated against the baselines on held-out episodes.

    python benchmarks/bench_train.py --json benchmarks/results/bench_train.json
           [--seeds 3] [--rounds 100] [--eval-episodes 10] [--speed-118 1] [--root DIR]
    python benchmarks/bench_train.py --speed-only --json benchmarks/results/bench_train.json

With ``--root`` the ieee30 runs come from a study store (``brfed study --root DIR``): the
same configuration trained once serves both, and the timings are those stored per round.

Written: per seed the evaluation of every policy (``trained``: the mean action, its D-FACTS
directions drawn by the actuator; ``trained_sampled``: a draw from the policy PPO trained; the
scripted ``zero``, ``random``, ``max_mtd``, ``eta_rule``), their mean and std over
the seeds, the learning curve (mean episodic reward per round, mean and std over seeds), the
wall time of the run split into environment stepping and learning, and the checks the issue
asks for:

* ``learning_curve_rises``: the mean reward of the last 10 rounds above the first 10 by more
  than 3 standard errors (per seed and pooled);
* ``beats_baselines``: each trained variant against each baseline on mean reward and on
  stealthy burst recall, and its mean FPR against 0.02;
* ``speed``: seconds for the R rounds on ieee30 (target 300) and, with ``--speed-118``, on
  ieee118 (target 900), beside the paper's figures (stealthy burst recall >= 0.95, sparse
  burst recall ~0.96, mean FPR 0.014 on 30-bus).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine, write  # noqa: E402

PAPER = {"stealthy_burst_recall": 0.95, "sparse_burst_recall": 0.96, "mean_fpr": 0.0135}
FIGS = ("mean_reward", "step_recall", "stealthy_burst_recall", "sparse_burst_recall",
        "stealthy_step_recall", "sparse_step_recall", "precision", "mean_fpr", "eta_q",
        "delta_cost_pct", "shed_mwh", "islanded_fraction", "mtd_effort")


def stored_run(root: str, preset: str, seed: int, rounds: int, eval_episodes: int) -> dict:
    """The run of the same configuration from a study store (``brfed study --root``): reused
    when finished, trained there otherwise; its timings are the stored per-round ones (the
    machine may have been shared while it trained: ``timing_source`` says so)."""
    from fedrl.cli.train import auto_envs
    from fedrl.studies.runs import RunStore
    from fedrl.train.config import TrainConfig
    from fedrl.train.evaluate import BASELINES

    store = RunStore(root, envs=auto_envs(TrainConfig().episodes))
    run = store.run(TrainConfig(preset=preset, seed=seed, rounds=rounds))
    rows = run.metrics
    t2 = time.perf_counter()
    ev = store.evaluation(run, episodes=eval_episodes, baselines=BASELINES,
                          trained=("trained", "trained_sampled"))
    return _record(preset, seed, run.config, rows, ev,
                   {"calibration_s": None,
                    "train_s": float(sum(r["wall_s"] for r in rows)),
                    "eval_s": time.perf_counter() - t2,
                    "timing_source": f"stored run {run.folder.root}"})


def _train(preset: str, seed: int, rounds: int) -> tuple:
    """Calibrate the env and train ``rounds`` rounds of the default configuration, timed:
    ``(cfg, rows, final state, timing)``; the rounds print every 10."""
    from fedrl.cli.train import auto_envs
    from fedrl.env import make_env
    from fedrl.train.config import TrainConfig
    from fedrl.train.loop import Trainer

    t0 = time.perf_counter()
    env = make_env(preset, seed=seed)
    env.reset(seed=seed)
    calib_s = time.perf_counter() - t0
    cfg = TrainConfig(preset=preset, seed=seed, rounds=rounds,
                      envs=auto_envs(TrainConfig().episodes))
    tr = Trainer(cfg, None, calibration=env.calibration_state())
    rows = []
    t1, c1 = time.perf_counter(), time.process_time()
    for r in range(rounds):
        rows.append(tr.run_round(r))
        if r % 10 == 9:
            print(f"  {preset} seed {seed} round {r + 1}: reward {rows[-1]['mean_reward']:.2f}",
                  flush=True)
    timing = {"calibration_s": calib_s, "train_s": time.perf_counter() - t1,
              "main_process_cpu_s": time.process_time() - c1}
    final = tr.final_state()
    tr.close()
    return cfg, rows, final, timing


def _round_timing(rows: list[dict]) -> dict:
    """The stored per-round timings of a run, summed (stages) or as medians."""
    return {"env_s": float(sum(r["env_s"] for r in rows)),
            "learn_s": float(sum(r["learn_s"] for r in rows)),
            "round_s_median": float(np.median([r["wall_s"] for r in rows])),
            "env_steps_per_s_median": float(np.median([r["env_steps_per_s"] for r in rows]))}


def one_run(preset: str, seed: int, rounds: int, eval_episodes: int) -> dict:
    from fedrl.train.evaluate import evaluate

    cfg, rows, final, timing = _train(preset, seed, rounds)
    t2 = time.perf_counter()
    ev = evaluate(final, episodes=eval_episodes)
    return _record(preset, seed, cfg, rows, ev,
                   {**timing, "eval_s": time.perf_counter() - t2,
                    "timing_source": "this process"})


def speed_run(preset: str, seed: int, rounds: int) -> dict:
    """Train ``rounds`` rounds of the default configuration and time them, nothing else: the
    speed figure, measured apart from the learning runs so that it can be taken on a quiet
    machine (the load average before and after is written beside it)."""
    load0 = os.getloadavg()
    cfg, rows, _, timing = _train(preset, seed, rounds)
    print(f"  {preset} seed {seed}: {rounds} rounds in {timing['train_s']:.0f} s", flush=True)
    return {"preset": preset, "seed": seed, "rounds": rounds, "envs": cfg.envs, **timing,
            **_round_timing(rows),
            "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()),
            "commit": _git_commit()}


def _git_commit() -> str | None:
    """The project's commit the timing is of (None outside a git checkout)."""
    import subprocess
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _record(preset: str, seed: int, cfg, rows: list[dict], ev: dict, timing: dict) -> dict:
    curve = [r["mean_reward"] for r in rows]
    first, last = np.array(curve[:10]), np.array(curve[-10:])
    se = float(np.sqrt(first.var(ddof=1) / first.size + last.var(ddof=1) / last.size))
    return {"seed": seed, "preset": preset, "config": cfg.to_dict(), "curve": curve,
            "rise": {"first10": float(first.mean()), "last10": float(last.mean()),
                     "stderr": se, "z": float((last.mean() - first.mean()) / max(se, 1e-12))},
            "timing": {**timing, **_round_timing(rows)},
            "evaluation": {p: {k: v[k] for k in FIGS} | {"per_mg": {
                a: {k: m[k] for k in FIGS if k in m} for a, m in v["per_mg"].items()}}
                for p, v in ev["policies"].items()}}


def summarise(runs: list[dict]) -> dict:
    pols = list(runs[0]["evaluation"])
    out = {}
    for p in pols:
        out[p] = {k: {"mean": float(np.mean([r["evaluation"][p][k] for r in runs])),
                      "std": float(np.std([r["evaluation"][p][k] for r in runs]))}
                  for k in FIGS}
    return out


def checks(summary: dict, runs: list[dict]) -> dict:
    curves = np.array([r["curve"] for r in runs])
    first, last = curves[:, :10].ravel(), curves[:, -10:].ravel()
    se = float(np.sqrt(first.var(ddof=1) / first.size + last.var(ddof=1) / last.size))
    rise = {"per_seed_z": [r["rise"]["z"] for r in runs],
            "pooled_first10": float(first.mean()), "pooled_last10": float(last.mean()),
            "pooled_z": float((last.mean() - first.mean()) / max(se, 1e-12))}
    rise["pass"] = rise["pooled_z"] > 3 and all(z > 3 for z in rise["per_seed_z"])
    beats = {}
    for t in ("trained", "trained_sampled"):
        beats[t] = {}
        for b in ("zero", "random", "max_mtd", "eta_rule"):
            row = {}
            for k in ("mean_reward", "stealthy_burst_recall"):
                # paired: every policy of a seed runs the same held-out episodes
                d = np.array([r["evaluation"][t][k] - r["evaluation"][b][k] for r in runs])
                row[k] = {"diff_per_seed": d.tolist(), "diff_mean": float(d.mean()),
                          "diff_stderr": float(d.std(ddof=1) / np.sqrt(d.size))
                          if d.size > 1 else float("nan"),
                          "better": bool(d.mean() > 0), "at_least": bool(d.mean() >= 0)}
            beats[t][b] = row
        beats[t]["mean_fpr_at_most_0.02"] = summary[t]["mean_fpr"]["mean"] <= 0.02
    return {"learning_curve_rises": rise, "beats_baselines": beats}


def plot(out: dict, path: Path) -> str:
    """The learning curve (training episodes of the sampled policy, mean and std over seeds)
    beside every policy's held-out evaluation, per episode (48 steps)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    res = out["ieee30"]
    m, s = np.array(res["curve_mean"]), np.array(res["curve_std"])
    x = np.arange(m.size)
    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    ax.plot(x, m, color="C0", label="trained: training episodes (mean over seeds)")
    ax.fill_between(x, m - s, m + s, color="C0", alpha=0.3)
    for i, b in enumerate(("trained", "max_mtd", "random", "eta_rule", "zero")):
        y = res["summary"][b]["mean_reward"]["mean"] * 48
        ax.axhline(y, ls="-" if b == "trained" else "--", lw=1.0, color=f"C{i + 1}",
                   label=f"{b}: held-out evaluation ({y:.1f})")
    ax.set_xlabel("round")
    ax.set_ylabel("mean episodic reward")
    ax.set_title(f"ieee30, {out['seeds']} seeds, R = {out['rounds']}")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    return str(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file (curves beside it)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=100)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--speed-118", type=int, default=1,
                    help="ieee118 runs (timing and evaluation; 0 skips)")
    ap.add_argument("--root", help="take (or train) the ieee30 runs from this study store "
                    "(brfed study --root): finished runs are reused, not trained again")
    ap.add_argument("--speed-only", action="store_true",
                    help="only time training (ieee30, and ieee118 with --speed-118), no "
                    "evaluation, and add it to the --json file's 'speed' as 'quiet_runs': "
                    "run it on an otherwise idle machine")
    ap.add_argument("--plot-only", action="store_true",
                    help="redraw the --json file's figure from its numbers, train nothing")
    args = ap.parse_args()
    if args.plot_only:
        out = json.loads(Path(args.json).read_text())
        plot(out, Path(args.json).with_suffix(".png"))
        return
    if args.speed_only:
        quiet_runs = [speed_run("ieee30", 0, args.rounds)]
        quiet_runs += [speed_run("ieee118", s, args.rounds) for s in range(args.speed_118)]
        out = json.loads(Path(args.json).read_text()) if args.json and \
            Path(args.json).exists() else {"benchmark": "train", "machine": machine()}
        # a preset not measured this time keeps its earlier quiet run
        earlier = [q for q in out.setdefault("speed", {}).get("quiet_runs", [])
                   if q["preset"] not in {r["preset"] for r in quiet_runs}]
        out["speed"]["quiet_runs"] = quiet_runs + earlier
        write(args.json, out)
        return
    runs = []
    for seed in range(args.seeds):
        print(f"ieee30 seed {seed} ...", flush=True)
        runs.append(stored_run(args.root, "ieee30", seed, args.rounds, args.eval_episodes)
                    if args.root else one_run("ieee30", seed, args.rounds, args.eval_episodes))
    summary = summarise(runs)
    curves = np.array([r["curve"] for r in runs])
    out = {"benchmark": "train", "machine": machine(), "rounds": args.rounds,
           "seeds": args.seeds, "paper": PAPER,
           "ieee30": {"summary": summary, "checks": checks(summary, runs),
                      "curve_mean": curves.mean(axis=0).tolist(),
                      "curve_std": curves.std(axis=0).tolist(), "runs": runs,
                      "train_s": [r["timing"]["train_s"] for r in runs]}}
    speed = {"ieee30_train_s": [r["timing"]["train_s"] for r in runs], "target_ieee30_s": 300}
    if args.speed_118:
        big = [stored_run(args.root, "ieee118", s, args.rounds, args.eval_episodes)
               if args.root else one_run("ieee118", s, args.rounds, args.eval_episodes)
               for s in range(args.speed_118)]
        out["ieee118"] = {"summary": summarise(big), "runs": big}
        speed["ieee118_train_s"] = [r["timing"]["train_s"] for r in big]
        speed["target_ieee118_s"] = 900
    if args.json and Path(args.json).exists():         # keep the idle-machine timings
        quiet = json.loads(Path(args.json).read_text()).get("speed", {}).get("quiet_runs")
        if quiet:
            speed["quiet_runs"] = quiet
    out["speed"] = speed
    if args.json:
        out["plot"] = plot(out, Path(args.json).with_suffix(".png"))
    write(args.json, out)


if __name__ == "__main__":
    main()
