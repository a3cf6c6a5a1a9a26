"""AC power flow speed: ours against pandapower, pypower and lightsim2grid, interleaved in one
process on the same changed loads, the same start and the same tolerance, answers checked.

    python benchmarks/bench_powerflow.py --json benchmarks/results/bench_powerflow.json

The problem of repetition ``r``: the case with every bus's Pd and Qd scaled by its own factor
drawn from U(0.9, 1.1) (seeded by ``r``), Newton-Raphson from MATPOWER's start (the case's Vm
and Va, the generators' Vg at their buses) to ``max |mismatch| <= 1e-8`` p.u., at most 10
iterations, no Q limits. Every peer's complex bus voltages are compared with ours in every
repetition; above ``--tol`` (1e-6 p.u.) the peer gets ``"mismatch"`` and no ratio.

**warm** (the solver object kept, a new load each repetition, iterations from the start above,
never from the previous answer): ours ``ACPowerFlow.solve(pd=, qd=)`` (flows and generator
outputs included); lightsim2grid ``update_loads_p/q`` + ``ac_pf`` on one ``LSGrid`` (voltages
only); pandapower ``runpp`` on one net (loads written into ``net.load``), plain and with
``recycle`` (its reuse of the internal ppc, Ybus and lookups); pypower ``makeSbus`` +
``newtonpf`` on a Ybus built once (pypower's own solver without its per-call set-up).

**cold** (a fresh object whose first solve is timed, in a process where every library is
already imported and compiled): ours ``ACPowerFlow(Network(case)).solve``; lightsim2grid
``init_from_matpower(ppc)`` + ``ac_pf``; pandapower ``runpp`` on a fresh copy of the converted
net (the copy is untimed); pypower ``runpf(ppc)`` (which is always cold: it keeps nothing).

pandapower gets the case through ``from_ppc`` with every bus's base kV set to one value and
``trafo_model="pi"``: the per-unit problem is unchanged, but with the case's own base kV
``from_ppc`` turns case300's 66 branches between buses of different base kV into "impedance"
elements without their line charging, and its default T transformer model differs from
MATPOWER's pi model (together the 0.107 p.u. difference an earlier version of this benchmark
timed unknowingly); case14/case57's base kV of 0 broke its conversion.
"""

from __future__ import annotations

import argparse
import copy

import _pin  # noqa: F401  (thread variables before numpy)
import numpy as np
from _common import case_for, pp_set_loads, quiet, to_ppc, write
from harness import Contender, clean, interleave, machine, summary

from gridopt import ACPowerFlow, Network

TOL = 1e-8              # p.u. mismatch, every solver
MAX_IT = 10
DEFAULT_CASES = ("case9,case14,case30,case57,case118,case300,case1354pegase,case2869pegase")


class Problem:
    """One case's data in every peer's format and the per-repetition loads."""

    def __init__(self, name: str, seed: int = 0) -> None:
        self.name = name
        self.case = case_for(name)
        self.net = Network(self.case)
        self.pd0 = self.case.bus[:, 2].copy()
        self.qd0 = self.case.bus[:, 3].copy()
        self.base = float(self.case.base_mva)
        self.seed = seed
        self.v_start = self.net.initial_voltage()

    def draw(self, rep: int) -> dict:
        rng = np.random.default_rng([self.seed, rep + 1000])
        s = rng.uniform(0.9, 1.1, self.case.n_bus)
        return {"rep": rep, "pd": self.pd0 * s, "qd": self.qd0 * s}

    def ppc(self, x: dict | None = None) -> dict:
        ppc = to_ppc(self.case)
        if x is not None:
            ppc["bus"][:, 2], ppc["bus"][:, 3] = x["pd"], x["qd"]
        return ppc


def v_diff(ours, theirs) -> float:
    """Largest |V_ours - V_peer| (p.u., complex) over the buses; inf if the peer failed."""
    if theirs is None:
        return np.inf
    theirs = np.asarray(theirs)
    if theirs.shape != ours.shape:
        return np.inf
    return float(np.max(np.abs(ours - theirs)))


# ---------------------------------------------------------------------- ours
def ours_warm(p: Problem) -> Contender:
    pf = ACPowerFlow(p.net)

    def run(x):
        r = pf.solve(pd=x["pd"] / p.base, qd=x["qd"] / p.base, tol=TOL, max_iter=MAX_IT)
        return r.v if r.converged else None
    return Contender("ours", run)


def ours_cold(p: Problem) -> Contender:
    def run(x):
        r = ACPowerFlow(Network(p.case)).solve(pd=x["pd"] / p.base, qd=x["qd"] / p.base,
                                                tol=TOL, max_iter=MAX_IT)
        return r.v if r.converged else None
    return Contender("ours", run)


# ---------------------------------------------------------------------- lightsim2grid
def _ls_model(ppc: dict):
    from lightsim2grid.network import init_from_matpower
    return init_from_matpower(ppc)


def lightsim_warm(p: Problem) -> Contender:
    model = _ls_model(p.ppc())
    loads = model.get_loads()
    bus = np.array([ld.bus_id for ld in loads])
    mask = np.ones(len(loads), bool)

    def run(v0):
        x = run.x
        model.update_loads_p(mask, x["pd"][bus].astype(np.float32))
        model.update_loads_q(mask, x["qd"][bus].astype(np.float32))
        v = model.ac_pf(v0, MAX_IT, TOL)
        return v if v.size else None

    def prepare(x):
        run.x = x
        return p.v_start.copy()          # ac_pf overwrites its start
    return Contender("lightsim2grid", run, prepare)


def lightsim_cold(p: Problem) -> Contender:
    def run(arg):
        ppc, v0 = arg
        v = _ls_model(ppc).ac_pf(v0, MAX_IT, TOL)
        return v if v.size else None
    return Contender("lightsim2grid", run, lambda x: (p.ppc(x), p.v_start.copy()))


# ---------------------------------------------------------------------- pandapower
def pandapower_net(p: Problem):
    from pandapower.converter.pypower import from_ppc
    ppc = p.ppc()
    ppc["bus"][:, 9] = 100.0            # one base kV: see the module docstring
    with np.errstate(all="ignore"):
        return from_ppc(ppc, f_hz=60, validate_conversion=False)


PP_OPTS = {"init": "results", "tolerance_mva": None, "max_iteration": MAX_IT,
           "trafo_model": "pi", "calculate_voltage_angles": True, "enforce_q_lims": False,
           "numba": True}


def _pp_opts(p: Problem) -> dict:
    return dict(PP_OPTS, tolerance_mva=TOL * p.base)


def _pp_start(net, p: Problem) -> None:
    """MATPOWER's start written where ``init="results"`` reads it."""
    net.res_bus["vm_pu"] = np.abs(p.v_start)
    net.res_bus["va_degree"] = np.rad2deg(np.angle(p.v_start))


def _pp_rows(net):
    """Case bus rows of pandapower's loads and of its static generators (from_ppc turns a
    negative load into an sgen)."""
    return (net.bus.index.get_indexer(net.load.bus), net.bus.index.get_indexer(net.sgen.bus))


def _pp_answer(net):
    if not net.converged:
        return None
    return net.res_bus.vm_pu.to_numpy() * np.exp(1j * np.deg2rad(net.res_bus.va_degree.to_numpy()))


def pandapower_warm(p: Problem, recycle: bool = False) -> Contender:
    import pandapower as pp
    net = pandapower_net(p)
    opts = _pp_opts(p)
    pp.runpp(net, **opts)
    rows = _pp_rows(net)
    if recycle:
        opts["recycle"] = {"bus_pq": True, "gen": False, "trafo": False}

    def run(x):
        pp_set_loads(net, rows, x)
        pp.runpp(net, **opts)
        return _pp_answer(net)

    def prepare(x):
        _pp_start(net, p)
        return x
    return Contender("pandapower_recycle" if recycle else "pandapower", run, prepare)


def pandapower_cold(p: Problem) -> Contender:
    import pandapower as pp
    net0 = pandapower_net(p)
    opts = _pp_opts(p)
    pp.runpp(net0, **opts)              # so that res_bus exists for the start
    rows = _pp_rows(net0)

    def prepare(x):
        net = copy.deepcopy(net0)
        for key in ("_ppc", "_pd2ppc_lookups", "_isolated_buses"):
            if key in net:
                net[key] = None
        pp_set_loads(net, rows, x)
        _pp_start(net, p)
        return net

    def run(net):
        pp.runpp(net, **opts)
        return _pp_answer(net)
    return Contender("pandapower", run, prepare)


# ---------------------------------------------------------------------- pypower
def _pypower_opts():
    from pypower.api import ppoption
    return ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=TOL, PF_MAX_IT=MAX_IT, ENFORCE_Q_LIMS=0)


def _pypower_v(p: Problem, v_int, i2e) -> np.ndarray:
    row = {int(b): k for k, b in enumerate(p.case.bus[:, 0])}
    v = np.full(p.case.n_bus, np.nan, complex)
    v[[row[int(b)] for b in i2e]] = v_int
    return v


def pypower_warm(p: Problem) -> Contender:
    from pypower.bustypes import bustypes
    from pypower.ext2int import ext2int
    from pypower.makeSbus import makeSbus
    from pypower.makeYbus import makeYbus
    from pypower.newtonpf import newtonpf
    opt = _pypower_opts()
    ppc = ext2int(p.ppc())
    bus, gen = ppc["bus"], ppc["gen"]
    i2e = ppc["order"]["bus"]["i2e"] if "order" in ppc else p.case.bus[:, 0]
    ext_row = {int(b): k for k, b in enumerate(p.case.bus[:, 0])}
    rows = np.array([ext_row[int(b)] for b in i2e])
    ybus, _, _ = makeYbus(ppc["baseMVA"], bus, ppc["branch"])
    ref, pv, pq = bustypes(bus, gen)
    v_start = p.v_start[rows]

    def run(x):
        bus[:, 2], bus[:, 3] = x["pd"][rows], x["qd"][rows]
        sbus = makeSbus(ppc["baseMVA"], bus, gen)
        v, ok, _ = newtonpf(ybus, sbus, v_start.copy(), ref, pv, pq, opt)
        return _pypower_v(p, v, i2e) if ok else None
    return Contender("pypower", run)


def pypower_cold(p: Problem) -> Contender:
    from pypower.api import runpf
    opt = _pypower_opts()

    def run(ppc):
        res, ok = runpf(ppc, opt)
        if not ok:
            return None
        b = res["bus"]
        v = b[:, 7] * np.exp(1j * np.deg2rad(b[:, 8]))
        row = {int(n): k for k, n in enumerate(p.case.bus[:, 0])}
        out = np.full(p.case.n_bus, np.nan, complex)
        out[[row[int(n)] for n in b[:, 0]]] = v
        return out
    return Contender("pypower", run, p.ppc)


WARM = {"lightsim2grid": lightsim_warm, "pandapower": pandapower_warm,
        "pandapower_recycle": lambda p: pandapower_warm(p, recycle=True),
        "pypower": pypower_warm}
COLD = {"lightsim2grid": lightsim_cold, "pandapower": pandapower_cold, "pypower": pypower_cold}


def contenders(p: Problem, peers: list[str], table: dict, mine) -> list[Contender]:
    cs = [mine(p)]
    failed = {}
    for name in peers:
        if name not in table:
            continue
        try:
            cs.append(table[name](p))
        except Exception as exc:        # a peer that cannot even be set up is a result
            failed[name] = {"status": "error", "error": f"{type(exc).__name__}: {exc}"[:300]}
    return cs, failed


def bench_case(name: str, peers: list[str], reps_warm: int, reps_cold: int, tol: float,
               seed: int = 0) -> dict:
    p = Problem(name, seed)
    ref = ACPowerFlow(p.net).solve(tol=TOL, max_iter=MAX_IT)
    out: dict = {"n_bus": p.case.n_bus, "n_branch": p.case.n_branch,
                 "iterations_base_case": ref.iterations, "tolerance_pu_voltage": tol,
                 "warm_means": "solver object kept; loads changed every repetition; Newton "
                               "from MATPOWER's start (not the previous answer)",
                 "cold_means": "fresh object built from in-memory case data + its first solve "
                               "(libraries already imported and JIT-compiled)"}
    for label, table, mine, reps in (("warm", WARM, ours_warm, reps_warm),
                                     ("cold", COLD, ours_cold, reps_cold)):
        cs, failed = contenders(p, peers, table, mine)
        res = interleave(cs, p.draw, reps=reps, warmup=2, compare=v_diff, tol=tol)
        res["peers"].update(failed)
        out[label] = clean(res)
        print(f"{name} {label}:\n{summary(res)}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--reps", type=int, default=30, help="warm repetitions")
    ap.add_argument("--reps-cold", type=int, default=10)
    ap.add_argument("--cases", default=DEFAULT_CASES)
    ap.add_argument("--peers", default="lightsim2grid,pandapower,pandapower_recycle,pypower")
    ap.add_argument("--tol", type=float, default=1e-6, help="largest |dV| (p.u.) for a match")
    args = ap.parse_args()
    quiet()
    results = {"benchmark": "ac_power_flow", "machine": machine(),
               "solver_tolerance_pu": TOL, "max_iterations": MAX_IT, "cases": {}}
    for name in args.cases.split(","):
        results["cases"][name] = bench_case(name, args.peers.split(","), args.reps,
                                            args.reps_cold, args.tol)
    write(args.json, results)


if __name__ == "__main__":
    main()
