"""What ``brfed study --jobs`` buys: a study's runs trained one after the other against side by
side, on this machine, interleaved, the runs checked equal.

    python benchmarks/bench_study_jobs.py --json benchmarks/results/bench_study_jobs.json

The work is the privacy study's plan at one seed (four runs, sigma_DP 0, 0.001, 0.01, 0.05) of
``--rounds`` rounds on ``--preset``. Contenders, each on a fresh store per repetition (the
detector calibration copied in, untimed, as a store that has made it once holds it):
``serial_envs1`` (``--jobs 1 --envs 1``), ``serial_envs2`` (``--jobs 1 --envs 2``, the default
on 2 cores) and ``jobs2_envs1`` (``--jobs 2 --envs 1``), interleaved ABBA. Wall time is what a
user waits; CPU is this process's and its children's (``getrusage``). Every run's metrics (less
their timings) must equal the serial ones at every repetition, or the contender gets no ratio.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import tempfile
import time
from pathlib import Path

import _pin  # noqa: F401  (thread variables before numpy)
from _common import quiet, write
from harness import Contender, interleave, machine

from fedrl.studies.paper import Settings, plan
from fedrl.studies.parallel import train_runs
from fedrl.studies.runs import RunStore
from fedrl.train.server import TIMING  # a round's timing fields: differ run to run


def cpu_all() -> float:
    """CPU seconds of this process and of its children that have ended."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--preset", default="ieee30")
    ap.add_argument("--rounds", type=int, default=5, help="rounds per run (5)")
    ap.add_argument("--repeat", type=int, default=2, help="timed repetitions (2)")
    args = ap.parse_args()
    quiet()
    s = Settings(presets=(args.preset,), seeds=1, rounds=args.rounds)
    configs = plan("privacy", s)
    work = Path(tempfile.mkdtemp(prefix="bench_study_jobs-"))
    seed_store = RunStore(work / "calibrated")
    t0 = time.perf_counter()
    seed_store._calibration(configs[0])                 # made once, copied into every store
    calibration_s = time.perf_counter() - t0
    roots = iter(range(10 ** 6))

    def fresh(_x) -> Path:
        root = work / f"store{next(roots)}"
        shutil.copytree(work / "calibrated" / "calibrations", root / "calibrations")
        return root

    def rows(store: RunStore) -> dict:
        return {store.folder(c).root.name: [{k: v for k, v in r.items() if k not in TIMING}
                                            for r in store.run(c).metrics] for c in configs}

    def serial(envs: int):
        def run(root: Path) -> dict:
            store = RunStore(root, envs=envs)
            for c in configs:
                store.run(c)
            return rows(store)
        return run

    def parallel(root: Path) -> dict:
        store = RunStore(root, envs=1)
        train_runs(store, configs, jobs=2)
        return rows(store)

    def same(a: dict, b: dict) -> float:
        return 0.0 if a == b else float("inf")

    try:
        res = interleave([Contender("serial_envs1", serial(1), fresh),
                          Contender("serial_envs2", serial(2), fresh),
                          Contender("jobs2_envs1", parallel, fresh)],
                         lambda r: r, reps=args.repeat, warmup=0, ours="serial_envs1",
                         compare=same, tol=0.0, order="abba", cpu=cpu_all)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rounds = len(configs) * args.rounds
    out = {"benchmark": "study_jobs", "machine": machine(), "preset": args.preset,
           "runs": len(configs), "rounds_per_run": args.rounds,
           "calibration_s_untimed": calibration_s, "clock_cpu": "self + children (getrusage)",
           "result": res,
           "rounds_per_s_wall": {n: rounds / (c["wall_ms"]["median"] / 1e3)
                                 for n, c in res["contenders"].items()}}
    write(args.json, out)


if __name__ == "__main__":
    main()
