"""AC power flow from 9 to 9241 buses: ours against lightsim2grid and pandapower, warm and cold,
the same problems and harness as ``bench_powerflow.py`` (changed loads each repetition,
MATPOWER's start, 1e-8 p.u., answers checked at 1e-6 p.u.), as a table and a log-log plot.

    python benchmarks/bench_scaling.py --json benchmarks/results/bench_scaling.json \
        --png benchmarks/results/bench_scaling.png

``cases.<name>.warm|cold`` hold the harness's full result; ``table`` one row per case with
the buses, every contender's median wall and CPU time and each peer's ratio (or its status).
"""

from __future__ import annotations

import argparse

import _pin  # noqa: F401  (thread variables before numpy)
from _common import quiet, write
from bench_powerflow import MAX_IT, TOL, bench_case
from harness import machine

CASES = "case9,case30,case118,case300,case1354pegase,case2869pegase,case9241pegase"


def reps_for(n_bus: int, reps: int, reps_cold: int) -> tuple[int, int]:
    """Fewer repetitions on the largest cases (a pandapower cold solve of 9241 buses takes
    about a second)."""
    if n_bus > 5000:
        return max(5, reps // 3), max(3, reps_cold // 2)
    return reps, reps_cold


def table_rows(cases: dict) -> list[dict]:
    rows = []
    for name, res in cases.items():
        row: dict = {"case": name, "n_bus": res["n_bus"]}
        for label in ("warm", "cold"):
            r = res[label]
            for who, c in r["contenders"].items():
                row[f"{who}_{label}_wall_ms"] = c["wall_ms"]["median"]
                row[f"{who}_{label}_cpu_ms"] = c["cpu_ms"]["median"]
            for who, v in r["peers"].items():
                if v["status"] == "ok":
                    row[f"ratio_{who}_{label}_wall"] = v["ratio_wall"]
                    row[f"ratio_{who}_{label}_cpu"] = v["ratio_cpu"]
                else:
                    row[f"{who}_{label}_status"] = v["status"]
                    row[f"{who}_{label}_max_diff"] = v.get("max_diff")
        rows.append(row)
    return rows


def plot(rows: list[dict], path: str, clock: str = "cpu") -> None:
    """Median time per solve against buses, log-log; CPU time by default (on a shared
    machine a long call is preempted more often than a short one, which inflates the wall
    time of the slower contender)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    colours = {"ours": "C0", "lightsim2grid": "C1", "pandapower": "C2"}
    for ax, label in zip(axes, ("warm", "cold")):
        for who, col in colours.items():
            pts = [(r["n_bus"], r[f"{who}_{label}_{clock}_ms"]) for r in rows
                   if f"{who}_{label}_{clock}_ms" in r and (who == "ours" or
                                                         f"{who}_{label}_status" not in r)]
            bad = [(r["n_bus"], r[f"{who}_{label}_{clock}_ms"]) for r in rows
                   if f"{who}_{label}_status" in r and f"{who}_{label}_{clock}_ms" in r]
            if pts:
                xs, ys = zip(*pts)
                ax.loglog(xs, ys, "o-", color=col, label=who)
            if bad:
                xs, ys = zip(*bad)
                ax.loglog(xs, ys, "x", color=col, ms=9, label=f"{who}: answer differs")
        ax.set_xlabel("buses")
        ax.set_title(f"AC power flow, {label} (median {clock} time)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("ms per solve")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--png", help="write the log-log plot to this file")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--reps-cold", type=int, default=8)
    ap.add_argument("--cases", default=CASES)
    ap.add_argument("--peers", default="lightsim2grid,pandapower")
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--replot", metavar="JSON", help="only redraw --png from this result file")
    args = ap.parse_args()
    quiet()
    if args.replot:
        import json
        with open(args.replot) as fh:
            plot(json.load(fh)["table"], args.png)
        return
    from _common import case_for
    cases = {}
    for name in args.cases.split(","):
        warm, cold = reps_for(case_for(name).n_bus, args.reps, args.reps_cold)
        cases[name] = bench_case(name, args.peers.split(","), warm, cold, args.tol)
    rows = table_rows(cases)
    results = {"benchmark": "ac_power_flow_scaling", "machine": machine(),
               "solver_tolerance_pu": TOL, "max_iterations": MAX_IT, "table": rows,
               "cases": cases}
    if args.png:
        plot(rows, args.png)
    write(args.json, results)


if __name__ == "__main__":
    main()
