"""DC OPF speed as the environment pays it: our compiled re-solve with new MTD (D-FACTS)
set-points and loads every repetition, against a plain cvxpy DPP re-solve of the same problem
(OSQP and Clarabel), pandapower ``rundcopp`` and pypower ``rundcopf``, interleaved in one
process, answers checked; the SOCP build and re-solve beside.

    python benchmarks/bench_opf.py --json benchmarks/results/bench_opf.json

The problem of repetition ``r`` (seeded by ``r``): 12 D-FACTS devices on lines (branches with
no transformer tap), evenly spread over the case, each at ``dx ~ U(-0.2, 0.2)`` (reactance
``x0 (1 + dx)``), and every bus's load scaled by ``U(0.95, 1.05)``. A peer's answer is
compared with ours in every repetition: the objective (generation cost) within 1e-6 relative
and every generator's dispatch within 0.1 MW (solvers differ by ~0.02 MW along case300's flat
cost directions at equal objectives); ``max_diff`` is in units of these tolerances (<= 1 is a
match), else ``"mismatch"`` and no ratio.

Groups (each a separate interleaved run):

* ``warm``: ours ``DCOPF.solve(dx=, pd_mw=, ac_check=False)`` (OSQP, the default for these
  quadratic-cost cases) vs ``cvxpy_osqp`` / ``cvxpy_clarabel``: the same ``cp.Problem``
  (built once, DPP) with its parameters set and ``Problem.solve(solver, warm_start=True)``
  (our input handling is shared by both sides; ``cvxpy_osqp`` gets our OSQP settings, so only
  the path differs, ``cvxpy_osqp_cvxpy_defaults`` cvxpy's, ``cvxpy_clarabel`` cvxpy's) and
  pandapower ``rundcopp`` on one net whose loads and line reactances are rewritten
  (pandapower has no re-solve: every call rebuilds its problem);
* ``warm_ac_check``: the same with our AC check of the dispatch on both sides (ours and the
  cvxpy peers, through ``DCOPF.solve(ac_check=True)``);
* ``warm_clarabel``: ours compiled for Clarabel vs ``cvxpy_clarabel`` (solver against solver);
* ``cold`` (a fresh object and its first solve, libraries imported): ours ``DCOPF(case, ...)``
  build + solve vs pandapower ``rundcopp`` on a fresh copy of the net (copy untimed) and pypower
  ``rundcopf(ppc)`` (always cold).
"""

from __future__ import annotations

import argparse
import copy

import _pin  # noqa: F401  (thread variables before numpy)
import numpy as np
from _common import case_for, pp_set_loads, quiet, to_ppc, write
from harness import Contender, clean, interleave, machine, summary

from gridopt import DCOPF, SOCPOPF, DFactsLine
from gridopt.opf.compiled import OSQP_DEFAULTS

OSQP = dict(OSQP_DEFAULTS)        # the cvxpy peer gets our OSQP settings: only the path differs

N_DFACTS = 12


class Problem:
    def __init__(self, name: str, seed: int = 0) -> None:
        self.name = name
        self.case = case_for(name)
        br = self.case.branch
        lines = np.flatnonzero((br[:, 8] == 0) & (br[:, 10] > 0))
        self.rows = lines[np.linspace(0, len(lines) - 1, N_DFACTS).astype(int)]   # 0-based
        self.devices = [DFactsLine(int(r) + 1, -0.2, 0.2) for r in self.rows]
        self.pd0 = self.case.bus[:, 2].copy()
        self.qd0 = self.case.bus[:, 3].copy()
        self.x0 = br[self.rows, 3].copy()
        self.seed = seed

    def draw(self, rep: int) -> dict:
        rng = np.random.default_rng([self.seed, rep + 1000])
        s = rng.uniform(0.95, 1.05, self.case.n_bus)
        return {"dx": rng.uniform(-0.2, 0.2, N_DFACTS), "pd": self.pd0 * s, "qd": self.qd0 * s}

    def ppc(self, x: dict) -> dict:
        ppc = to_ppc(self.case)
        ppc["bus"][:, 2], ppc["bus"][:, 3] = x["pd"], x["qd"]
        ppc["branch"][self.rows, 3] = self.x0 * (1 + x["dx"])
        return ppc

    def opf(self, solver: str | None = None, plain: bool = False,
            settings: dict | None = None) -> DCOPF:
        opf = DCOPF(self.case, dfacts=self.devices, solver=solver, solver_settings=settings)
        if plain:          # cvxpy's own Problem.solve on the same DPP problem
            opf.compiled.fallback_reason = "benchmark peer: plain cvxpy Problem.solve"
        return opf


TOL_OBJECTIVE = 1e-6      # relative
TOL_PG_MW = 0.1           # per generator; flat cost directions leave solvers this much play


def answer_diff(ours, theirs) -> float:
    """``max(|df| / |f| / TOL_OBJECTIVE, max |dpg| / TOL_PG_MW)``: 1 is the tolerance."""
    if theirs is None:
        return np.inf
    f0, pg0 = ours
    f1, pg1 = theirs
    return max(abs(f1 - f0) / max(abs(f0), 1.0) / TOL_OBJECTIVE,
               float(np.max(np.abs(pg1 - pg0))) / TOL_PG_MW)


def our_opf(p: Problem, name: str, solver=None, plain=False, ac_check=False,
            settings=None) -> Contender:
    opf = p.opf(solver, plain, settings)
    opf.solve(ac_check=False)

    def run(x):
        r = opf.solve(dx=x["dx"], pd_mw=x["pd"], qd_mvar=x["qd"], ac_check=ac_check)
        if ac_check and not r.ac_check.converged:
            return None
        return r.objective, r.pg
    return Contender(name, run)


def ours_cold(p: Problem) -> Contender:
    def run(x):
        r = p.opf().solve(dx=x["dx"], pd_mw=x["pd"], qd_mvar=x["qd"], ac_check=False)
        return r.objective, r.pg
    return Contender("ours", run)


# ---------------------------------------------------------------------- pandapower
def pandapower_net(p: Problem):
    from pandapower.converter.pypower import from_ppc
    ppc = to_ppc(p.case)
    ppc["bus"][:, 9] = 100.0     # one base kV: lines stay lines (see bench_powerflow)
    with np.errstate(all="ignore"):
        net = from_ppc(ppc, f_hz=60, validate_conversion=False)
    br = net._from_ppc_lookups["branch"]
    kinds = br["element_type"].to_numpy()[p.rows]
    if not np.all(kinds == "line"):
        raise RuntimeError(f"D-FACTS rows not all pandapower lines: {set(kinds)}")
    lines = br["element"].to_numpy()[p.rows].astype(int)
    gl = net._from_ppc_lookups["gen"]
    return net, lines, gl


def _pp_apply(net, rows, lines, xline0, x) -> None:
    pp_set_loads(net, rows, x)
    net.line.loc[lines, "x_ohm_per_km"] = xline0 * (1 + x["dx"])


def _pp_answer(net, gl, n_gen):
    if not net.OPF_converged:
        return None
    pg = np.zeros(n_gen)
    for kind, table in (("gen", net.res_gen), ("ext_grid", net.res_ext_grid),
                        ("sgen", net.res_sgen)):
        sel = gl["element_type"].to_numpy() == kind
        if sel.any():
            pg[sel] = table.loc[gl["element"].to_numpy()[sel].astype(int), "p_mw"].to_numpy()
    return float(net.res_cost), pg


def _pp_setup(p: Problem):
    import pandapower as pp
    net, lines, gl = pandapower_net(p)
    rows = (net.bus.index.get_indexer(net.load.bus), net.bus.index.get_indexer(net.sgen.bus))
    xline0 = net.line.loc[lines, "x_ohm_per_km"].to_numpy().copy()
    pp.rundcopp(net)
    return pp, net, lines, gl, rows, xline0


def pandapower_warm(p: Problem) -> Contender:
    pp, net, lines, gl, rows, xline0 = _pp_setup(p)

    def run(x):
        _pp_apply(net, rows, lines, xline0, x)
        pp.rundcopp(net)
        return _pp_answer(net, gl, p.case.n_gen)
    return Contender("pandapower", run)


def pandapower_cold(p: Problem) -> Contender:
    pp, net0, lines, gl, rows, xline0 = _pp_setup(p)

    def prepare(x):
        net = copy.deepcopy(net0)
        net["_ppc"] = None
        _pp_apply(net, rows, lines, xline0, x)
        return net

    def run(net):
        pp.rundcopp(net)
        return _pp_answer(net, gl, p.case.n_gen)
    return Contender("pandapower", run, prepare)


def pypower_cold(p: Problem) -> Contender:
    from pypower.api import ppoption, rundcopf
    opt = ppoption(VERBOSE=0, OUT_ALL=0)

    def run(ppc):
        r = rundcopf(ppc, opt)
        return (float(r["f"]), r["gen"][:, 1].copy()) if r["success"] else None
    return Contender("pypower", run, p.ppc)


def _safe(build, *a, **k):
    try:
        return build(*a, **k), None
    except Exception as exc:
        return None, f"{type(exc).__name__}: {exc}"[:300]


def group(p: Problem, makers: list, reps: int, tol: float, label: str) -> dict:
    cs, failed = [], {}
    for name, make in makers:
        c, err = _safe(make)
        if c is None:
            failed[name] = {"status": "error", "error": err}
        else:
            cs.append(c)
    res = interleave(cs, p.draw, reps=reps, warmup=2, compare=answer_diff, tol=tol)
    res["peers"].update(failed)
    print(f"{p.name} {label}:\n{summary(res)}", flush=True)
    return clean(res)


def bench_case(name: str, reps: int, reps_cold: int, tol: float, socp: bool) -> dict:
    p = Problem(name)
    probe = p.opf()
    out: dict = {"n_bus": p.case.n_bus, "n_dfacts": N_DFACTS,
                 "dfacts_rows": [int(r) + 1 for r in p.rows], "our_solver": probe.solver,
                 "tolerance": tol,
                 "compare": f"max(|df|/|f| / {TOL_OBJECTIVE:g}, max|dpg| / {TOL_PG_MW:g} MW);"
                            " 1 is the tolerance; f = generation cost",
                 "warm_means": "object built once; new D-FACTS set-points and loads every "
                               "repetition (what the environment pays per microgrid and step)",
                 "cold_means": "a fresh OPF object from in-memory case data + its first solve"}
    out["warm"] = group(p, [
        ("ours", lambda: our_opf(p, "ours")),
        ("cvxpy_osqp", lambda: our_opf(p, "cvxpy_osqp", "OSQP", plain=True, settings=OSQP)),
        ("cvxpy_osqp_cvxpy_defaults", lambda: our_opf(p, "cvxpy_osqp_cvxpy_defaults", "OSQP",
                                                      plain=True)),
        ("cvxpy_clarabel", lambda: our_opf(p, "cvxpy_clarabel", "CLARABEL", plain=True)),
        ("pandapower", lambda: pandapower_warm(p))], reps, tol, "warm")
    out["warm_ac_check"] = group(p, [
        ("ours", lambda: our_opf(p, "ours", ac_check=True)),
        ("cvxpy_osqp", lambda: our_opf(p, "cvxpy_osqp", "OSQP", plain=True, ac_check=True,
                                       settings=OSQP)),
        ("cvxpy_clarabel", lambda: our_opf(p, "cvxpy_clarabel", "CLARABEL", plain=True,
                                           ac_check=True))], reps, tol, "warm + AC check")
    out["warm_clarabel"] = group(p, [
        ("ours", lambda: our_opf(p, "ours", "CLARABEL")),
        ("cvxpy_clarabel", lambda: our_opf(p, "cvxpy_clarabel", "CLARABEL", plain=True))],
        reps, tol, "warm, Clarabel on both sides")
    out["cold"] = group(p, [("ours", lambda: ours_cold(p)),
                            ("pandapower", lambda: pandapower_cold(p)),
                            ("pypower", lambda: pypower_cold(p))], reps_cold, tol, "cold")
    if socp:
        # no peer re-solves our SOCP relaxation: its times stand alone (medians, harness)
        s = SOCPOPF(p.case, dfacts=p.devices)
        s.solve(ac_check=False)
        res = interleave([Contender("ours", lambda x: s.solve(dx=x["dx"], pd_mw=x["pd"],
                                                              qd_mvar=x["qd"],
                                                              ac_check=False))],
                         p.draw, reps=max(5, reps // 3), warmup=1)
        out["socp_resolve"] = clean(res)["contenders"]["ours"]
        res = interleave([Contender("ours", lambda x: SOCPOPF(p.case, dfacts=p.devices).solve(
            dx=x["dx"], pd_mw=x["pd"], qd_mvar=x["qd"], ac_check=False))],
            p.draw, reps=3, warmup=1)
        out["socp_build_and_solve"] = clean(res)["contenders"]["ours"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--reps-cold", type=int, default=8)
    ap.add_argument("--cases", default="case30,case118,case300")
    ap.add_argument("--tol", type=float, default=1.0, help="in units of the tolerances above")
    ap.add_argument("--no-socp", action="store_true")
    args = ap.parse_args()
    quiet()
    results = {"benchmark": "opf", "machine": machine(), "cases": {}}
    for name in args.cases.split(","):
        results["cases"][name] = bench_case(name, args.reps, args.reps_cold, args.tol,
                                            not args.no_socp)
    write(args.json, results)


if __name__ == "__main__":
    main()
