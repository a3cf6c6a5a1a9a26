"""Big MATPOWER cases: load, AC power flow, DC OPF build and re-solve, each case in a fresh
subprocess so that its peak RSS is its own.

    python benchmarks/bench_bigcases.py --json benchmarks/results/bench_bigcases.json \
        [--cases case1354pegase,case2869pegase,case9241pegase] [--repeat 10]

Per case (CPU time by ``time.process_time`` with one BLAS/OpenMP thread, wall time beside it):
``load_s`` (parse the ``.m`` file and build the :class:`~gridopt.Network`), ``acpf_first_s``
(the first AC power flow, which builds the Newton layout and the LU's symbolic work),
``acpf_ms`` (median of repeated solves from the case's start, the layout cached) and
``acpf_fallbacks`` (factorisations that left the compiled loop for SuperLU: 0 is the target),
``opf_build_s`` (``DCOPF(case, dfacts=12 lines)``: cvxpy's canonicalisation and our compiled
map), ``opf_first_solve_s``, ``opf_resolve_ms`` (median re-solve with new D-FACTS set-points
and loads), ``total_s`` (load + AC PF + DC OPF build) and the peak RSS after each phase
(``ru_maxrss``: the process's high-water mark, imports included; ``rss_base_mb`` is that mark
after the imports and a warm-up on case30, which also compiles/loads the numba kernels).
The targets of the issue are written beside the numbers (``targets``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

N_DFACTS = 12
TARGETS = {
    "case2869pegase": {"opf_build_s": 1.5, "opf_build_rss_mb": 800.0, "opf_resolve_ms": 40.0,
                       "acpf_ms": 12.0, "acpf_fallbacks": 0},
    "case9241pegase": {"total_s": 8.0, "rss_peak_mb": 3072.0},
}


def _rss_mb() -> float:
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # kB on Linux


def _timed(fn):
    import time
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def run_case(name: str, repeat: int, seed: int) -> dict:
    """Everything measured on one case (in this process)."""
    import time
    import warnings

    import numpy as np
    warnings.filterwarnings("ignore")
    from _common import case_for

    from gridopt import DCOPF, DFactsLine, Network, load_case
    from gridopt.errors import GridoptError
    from gridopt.powerflow import ACPowerFlow

    # warm-up: numba kernels loaded (or compiled) and cvxpy's imports, outside the timings
    small = Network(load_case("case30"))
    ACPowerFlow(small).solve()
    DCOPF(small).solve(ac_check=False)
    out: dict = {"rss_base_mb": _rss_mb()}

    def load():
        case = case_for(name)
        return case, Network(case)
    (case, net), out["load_s"], out["load_wall_s"] = _timed(load)
    out.update(n_bus=net.n_bus, n_branch=net.n_branch, n_gen=net.n_gen)
    pf = ACPowerFlow(net)
    res, out["acpf_first_s"], out["acpf_first_wall_s"] = _timed(lambda: pf.solve(max_iter=30))
    out["acpf_converged"] = bool(res.converged)
    out["acpf_iterations"] = int(res.iterations)
    cpu, wall = [], []
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        pf.solve(max_iter=30)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    out["acpf_ms"] = 1e3 * float(np.median(cpu))
    out["acpf_wall_ms"] = 1e3 * float(np.median(wall))
    out["acpf_fallbacks"] = int(sum(nr.fallbacks for nr in pf._nr.values()))
    out["rss_after_acpf_mb"] = _rss_mb()

    rows = np.linspace(1, case.n_branch, N_DFACTS, dtype=int)
    devices = [DFactsLine(int(r), -0.2, 0.2) for r in rows]
    opf, out["opf_build_s"], out["opf_build_wall_s"] = _timed(
        lambda: DCOPF(net, dfacts=devices))
    out["opf_build_rss_mb"] = _rss_mb()
    out["opf_solver"] = opf.solver
    out["opf_fast_path"] = opf.compiled.fallback_reason is None
    try:
        first, out["opf_first_solve_s"], _ = _timed(lambda: opf.solve(ac_check=False))
        out["opf_objective"] = float(first.objective)
    except GridoptError as exc:          # a failed solve is a result, the rest still runs
        out["opf_first_solve_error"] = f"{type(exc).__name__}: {exc}"
    rng = np.random.default_rng(seed)
    pd0 = opf.pd0 * opf.base
    cpu, wall, failed, refined = [], [], 0, 0
    for _ in range(repeat):
        dx = rng.uniform(-0.2, 0.2, len(devices))
        pd = pd0 * rng.uniform(0.95, 1.05, pd0.size)
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            opf.solve(dx=dx, pd_mw=pd, ac_check=False)
        except GridoptError:
            failed += 1
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        last = opf.compiled.last_outcome
        refined += bool(last is not None and last.refined)
    out["opf_resolve_ms"] = 1e3 * float(np.median(cpu))
    out["opf_resolve_wall_ms"] = 1e3 * float(np.median(wall))
    out["opf_resolve_failed"] = failed
    out["opf_resolve_refined"] = refined
    out["total_s"] = out["load_s"] + out["acpf_first_s"] + out["opf_build_s"]
    out["total_wall_s"] = out["load_wall_s"] + out["acpf_first_wall_s"] + out["opf_build_wall_s"]
    out["rss_peak_mb"] = _rss_mb()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--cases", default="case1354pegase,case2869pegase,case9241pegase")
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(run_case(args.child, args.repeat, args.seed)))
        return
    from _common import machine, write
    results = {"benchmark": "big cases", "machine": machine(), "targets": TARGETS, "cases": {}}
    here = Path(__file__).resolve().parent
    for name in args.cases.split(","):
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", name,
                               "--repeat", str(args.repeat), "--seed", str(args.seed)],
                              capture_output=True, text=True, cwd=here, check=False)
        if proc.returncode != 0:
            results["cases"][name] = {"error": proc.stderr.strip().splitlines()[-1:]}
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        goal = TARGETS.get(name, {})
        row["meets"] = {k: (row[k] <= v) for k, v in goal.items() if k in row}
        results["cases"][name] = row
    write(args.json, results)


if __name__ == "__main__":
    main()
