"""brfed pf and brfed opf: the grid core's one-step jobs."""

from __future__ import annotations

import argparse
import math
import sys

from fedrl.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    InputError,
    check_writable,
    emit,
    finite_float,
    load,
    pairs,
    require_at_least,
    require_branch_rows,
    require_buses,
    require_positive,
    solver_output_to_stderr,
    voltage_band,
)

# Newton converges in a handful of iterations or not at all; a larger bound only overflows
MAX_NEWTON_ITERATIONS = 1_000_000


# ---------------------------------------------------------------------------- pf
def cmd_pf(args: argparse.Namespace) -> int:
    from gridopt import Network, run_ac_pf

    require_positive(args.tol, "--tol", " (p.u.)")
    require_at_least(args.max_iter, "--max-iter", 1)
    if args.max_iter > MAX_NEWTON_ITERATIONS:       # the compiled loop counts in 64 bits
        raise InputError(f"--max-iter must be <= {MAX_NEWTON_ITERATIONS}, got {args.max_iter}")
    case = load(args.case)
    net = Network(case)
    # one solve per process: numpy's Newton loop, cheaper here than loading numba's kernels
    res = run_ac_pf(net, enforce_q_limits=args.enforce_q_limits, tol=args.tol,
                    max_iter=args.max_iter, compiled=False)
    gens = _generator_table(case, net, res)
    branches = _branch_table(case, net, res)
    if args.json:
        emit({
            "case": case.name, "status": "converged" if res.converged else "not_converged",
            **({} if res.converged else {"error": f"the Newton iterations did not converge in "
                                                  f"{res.iterations} (--max-iter "
                                                  f"{args.max_iter}, --tol {args.tol:g})"}),
            "converged": bool(res.converged), "iterations": res.iterations,
            "mismatch": float(res.mismatch), "bus": res.bus.tolist(), "vm": res.vm.tolist(),
            "va_deg": res.va_deg.tolist(), "pg": res.pg.tolist(), "qg": res.qg.tolist(),
            "pf": res.pf.tolist(), "qf": res.qf.tolist(), "pt": res.pt.tolist(),
            "qt": res.qt.tolist(), "losses_mw": float(res.losses_mw),
            "slack_bus": res.slack_bus, "q_limited_gen_rows": (res.q_limited + 1).tolist(),
            "q_limit_infeasible": bool(res.q_limit_infeasible),
            "gen": gens, "branch": branches,
        })
    else:
        state = "converged" if res.converged else "DID NOT CONVERGE"
        print(f"{case.name}: AC power flow {state} in {res.iterations} iterations "
              f"(max mismatch {res.mismatch:.2e} p.u.), losses {res.losses_mw:.3f} MW")
        print(f"{'bus':>6} {'Vm (p.u.)':>10} {'Va (deg)':>10}")
        for b, vm, va in zip(res.bus, res.vm, res.va_deg):
            print(f"{b:>6d} {vm:>10.5f} {va:>10.4f}")
        _print_generators(gens, args.enforce_q_limits)
        _print_branches(branches)
    return EXIT_OK if res.converged else EXIT_FAILED


# MVAr: a generator's Q beyond its limit by more than this is flagged (the solver's tolerance
# on 1e-8 p.u. mismatches is far below it)
Q_LIMIT_TOL_MVAR = 1e-4


def _generator_table(case, net, res) -> dict:
    """Per case generator row: bus, P, Q, the Q limits and a flag. ``flag`` is ``"off"`` (out
    of service), ``"at_qmax"``/``"at_qmin"`` (held at a limit and made PQ by
    ``--enforce-q-limits``), ``"above_qmax"``/``"below_qmin"`` (outside a limit, not enforced),
    or null; ``q_flagged_rows`` lists the 1-based rows with a Q flag."""
    from gridopt import idx

    gen = case.gen
    on = set(net.gen_rows.tolist())
    held = set(res.q_limited.tolist())
    flags: list[str | None] = []
    for k in range(case.n_gen):
        qg, qmax, qmin = res.qg[k], gen[k, idx.QMAX], gen[k, idx.QMIN]
        if k not in on:
            flags.append("off")
        elif k in held:
            flags.append("at_qmax" if abs(qg - qmax) <= abs(qg - qmin) else "at_qmin")
        elif qg > qmax + Q_LIMIT_TOL_MVAR:
            flags.append("above_qmax")
        elif qg < qmin - Q_LIMIT_TOL_MVAR:
            flags.append("below_qmin")
        else:
            flags.append(None)
    return {"row": list(range(1, case.n_gen + 1)),
            "bus": [int(b) for b in gen[:, idx.GEN_BUS]],
            "in_service": [k in on for k in range(case.n_gen)],
            "pg_mw": [float(x) for x in res.pg], "qg_mvar": [float(x) for x in res.qg],
            "qmin_mvar": [float(x) for x in gen[:, idx.QMIN]],
            "qmax_mvar": [float(x) for x in gen[:, idx.QMAX]],
            "flag": flags,
            "q_flagged_rows": [k + 1 for k, f in enumerate(flags) if f not in (None, "off")]}


def _branch_table(case, net, res) -> dict:
    """Per case branch row: from-to buses, P/Q at both ends, losses, loading (null unrated)."""
    from gridopt import idx

    br = case.branch
    on = set(net.branch_rows.tolist())
    loading = res.loading_pct(case)
    return {"row": list(range(1, case.n_branch + 1)),
            "from_bus": [int(b) for b in br[:, idx.F_BUS]],
            "to_bus": [int(b) for b in br[:, idx.T_BUS]],
            "in_service": [k in on for k in range(case.n_branch)],
            "pf_mw": [float(x) for x in res.pf], "qf_mvar": [float(x) for x in res.qf],
            "pt_mw": [float(x) for x in res.pt], "qt_mvar": [float(x) for x in res.qt],
            "loss_mw": [float(a + b) for a, b in zip(res.pf, res.pt)],
            "rate_a_mva": [float(x) for x in br[:, idx.RATE_A]],
            "loading_pct": [float(x) if math.isfinite(x) and k in on else None
                            for k, x in enumerate(loading)]}


_FLAG_TEXT = {None: "", "off": "out of service", "at_qmax": "Q-limited at QMAX (PQ)",
              "at_qmin": "Q-limited at QMIN (PQ)", "above_qmax": "ABOVE QMAX",
              "below_qmin": "BELOW QMIN"}


def _print_generators(g: dict, enforced: bool) -> None:
    print()
    print(f"{'gen':>5} {'bus':>6} {'Pg (MW)':>10} {'Qg (MVAr)':>10} {'Qmin':>9} {'Qmax':>9}  flag")
    for i, row in enumerate(g["row"]):
        print(f"{row:>5d} {g['bus'][i]:>6d} {g['pg_mw'][i]:>10.3f} {g['qg_mvar'][i]:>10.3f} "
              f"{g['qmin_mvar'][i]:>9.2f} {g['qmax_mvar'][i]:>9.2f}  {_FLAG_TEXT[g['flag'][i]]}")
    n = len(g["q_flagged_rows"])
    if n:
        what = "held at a Q limit" if enforced else \
            "outside their Q limits (--enforce-q-limits holds them at the limit)"
        print(f"{n} generator(s) {what}: rows {', '.join(map(str, g['q_flagged_rows']))}")
    else:
        print("every in-service generator within its Q limits")


def _print_branches(b: dict) -> None:
    print()
    print(f"{'branch':>6} {'from':>5} {'to':>5} {'Pf (MW)':>10} {'Qf (MVAr)':>10} "
          f"{'Pt (MW)':>10} {'Qt (MVAr)':>10} {'loss MW':>8} {'loading':>8}")
    for i, row in enumerate(b["row"]):
        if not b["in_service"][i]:
            tail = f"{'':>54}out of service"
        else:
            load = b["loading_pct"][i]
            tail = (f"{b['pf_mw'][i]:>10.3f} {b['qf_mvar'][i]:>10.3f} {b['pt_mw'][i]:>10.3f} "
                    f"{b['qt_mvar'][i]:>10.3f} {b['loss_mw'][i]:>8.3f} "
                    + (f"{load:>7.1f}%" if load is not None else f"{'-':>8}"))
        print(f"{row:>6d} {b['from_bus'][i]:>5d} {b['to_bus'][i]:>5d} {tail}")
    if all(x is None for x in b["loading_pct"]):
        print("no thermal ratings in the case (rateA = 0): loadings undefined")


# ---------------------------------------------------------------------------- opf
def cmd_opf(args: argparse.Namespace) -> int:
    from gridopt import BESUnit, DFactsLine
    from gridopt.errors import OPFError
    from gridopt.opf import FORMULATIONS

    dfacts = pairs(args.dfacts, "--dfacts")
    bes_set = pairs(args.bes, "--bes")
    export = pairs(args.export, "--export")
    if len(export) > 1:
        raise InputError("--export takes one BUS=MW pair (the boundary bus)")
    for row, dx in dfacts.items():
        if dx <= -1.0:
            raise InputError(f"--dfacts {row}={dx}: the reactance change must be > -1 (x > 0)")
    require_positive(args.dt, "--dt", " (hours)")
    require_positive(args.bes_mwh, "--bes-mwh", " (MWh)")
    require_positive(args.bes_pmax, "--bes-pmax", " (MW)")
    if not 0.0 <= args.soc <= 1.0:
        raise InputError(f"--soc must be a fraction in [0, 1], got {args.soc:g}")
    for bus, mw in bes_set.items():
        # refused rather than clipped: a set-point is the experiment's input, and a silently
        # different one would answer another question
        if abs(mw) > args.bes_pmax:
            raise InputError(f"--bes {bus}={mw:g}: the BES set-point is outside the battery's "
                             f"range [{-args.bes_pmax:g}, {args.bes_pmax:g}] MW (--bes-pmax)")
    if args.plot:
        check_writable(args.plot, "--plot")
    case = load(args.case)
    require_branch_rows(case, dfacts, "--dfacts")
    require_buses(case, bes_set, "--bes")
    require_buses(case, export, "--export")
    devices = [DFactsLine(row, dx_min=min(dx, 0.0), dx_max=max(dx, 0.0))
               for row, dx in dfacts.items()]
    units = [BESUnit(int(bus), e_mwh=args.bes_mwh, p_mw=args.bes_pmax) for bus in bes_set]
    boundary, export_mw = (next(iter(export.items())) if export else (None, 0.0))
    cls = FORMULATIONS[args.formulation]
    soc = [args.soc * u.e_mwh for u in units]
    with solver_output_to_stderr():             # a solver's banner never reaches stdout
        opf = cls(case, dfacts=devices, bes=units, boundary_bus=boundary, solver=args.solver,
                  dt_h=args.dt, v_band=args.v_band)
    common = {"soc_mwh": soc or None, "export_mw": export_mw, "islanded": args.islanded}
    try:
        with solver_output_to_stderr():
            res = opf.solve(dx=list(dfacts.values()) or None,
                            bes_mw=list(bes_set.values()) or None, **common)
    except OPFError as exc:
        if args.json:
            emit({"case": case.name, "status": getattr(exc, "status", "error"),
                   "error": str(exc), "family": getattr(exc, "family", None)})
        else:
            print(f"brfed opf: {exc}", file=sys.stderr)
        return EXIT_FAILED
    setpoints = _setpoints(case, opf, dfacts, bes_set, soc, boundary, export_mw, args.islanded)
    reference = _reference(opf, res, bool(dfacts) or any(bes_set.values()), common)
    out = res.to_dict(arrays=True)
    out = {"case": case.name, "formulation": args.formulation, **out,
           "dfacts": {str(k): v for k, v in dfacts.items()}, "boundary_bus": boundary,
           "setpoints": setpoints, "reference": reference,
           "compile_time_s": opf.compiled.compile_time}
    if args.plot:
        from fedrl.plots import plot_opf
        out["plot"] = str(plot_opf(case, res, args.plot))
        if not args.json:
            print(f"wrote {out['plot']}")
    if args.json:
        emit(out)
        return EXIT_OK
    _print_opf(case, res, args, setpoints, reference)
    return EXIT_OK


def _setpoints(case, opf, dfacts: dict, bes_set: dict, soc: list, boundary: int | None,
               export_mw: float, islanded: bool) -> dict:
    """The MTD and operating set-points the solve applied, with each D-FACTS branch's ends and
    reactances (p.u.): what the text output echoes and ``--json`` carries as ``setpoints``."""
    from gridopt import idx

    lines = []
    for row, dx in dfacts.items():
        br = case.branch[row - 1]
        x0 = float(br[idx.BR_X])
        lines.append({"branch": int(row), "from_bus": int(br[idx.F_BUS]),
                      "to_bus": int(br[idx.T_BUS]), "x0": x0, "dx": float(dx),
                      "x": x0 * (1.0 + dx)})
    units = [{"bus": int(u.bus), "setpoint_mw": float(mw), "soc_mwh": float(e),
              "e_mwh": float(u.e_mwh), "p_max_mw": float(u.p_mw)}
             for u, mw, e in zip(opf.bes, bes_set.values(), soc)]
    export = {"bus": int(boundary), "mw": float(export_mw)} if boundary is not None else None
    return {"dfacts": lines, "bes": units, "export": export, "islanded": bool(islanded)}


def _reference(opf, res, has_mtd: bool, common: dict) -> dict:
    """The no-MTD reference: the same OPF solved once with every D-FACTS device at its base
    reactance and every BES idle (same loads, SOC, export and islanding), and the MTD's cost
    against it. Without MTD set-points the reference is the dispatch itself (no second solve).
    A reference that fails is reported (``status``, ``error``), not raised."""
    from gridopt.errors import OPFError

    if has_mtd:
        try:
            with solver_output_to_stderr():
                ref = opf.solve(dx=None if not opf.dfacts else [0.0] * len(opf.dfacts),
                                bes_mw=[0.0] * len(opf.bes) or None, ac_check=False, **common)
        except OPFError as exc:
            return {"status": getattr(exc, "status", "error"), "error": str(exc),
                    "objective": None, "total_cost": None, "pg": None, "mtd_cost": None,
                    "mtd_cost_pct": None, "mtd_total_cost": None, "solved": True}
    else:
        ref = res
    delta = res.objective - ref.objective
    pct = 100.0 * delta / abs(ref.objective) if ref.objective else float("nan")
    return {"status": ref.status, "error": None, "objective": float(ref.objective),
            "total_cost": float(ref.total_cost), "pg": [float(x) for x in ref.pg],
            "mtd_cost": float(delta), "mtd_cost_pct": pct,
            "mtd_total_cost": float(res.total_cost - ref.total_cost), "solved": has_mtd}


def _print_opf(case, res, args, setpoints: dict, reference: dict) -> None:
    ac = res.ac_check
    print(f"{case.name}: {args.formulation.upper()} OPF {res.status} with {res.solver} in "
          f"{res.solve_time_s * 1e3:.1f} ms ({res.iterations} iterations)")
    _print_setpoints(setpoints)
    print(f"  operating cost {res.objective:.6f} $/h   penalties {res.penalty:.4f} $/h   "
          f"load shed {res.shed_total_mw:.3f} MW   line slack {res.line_slack_mw.sum():.3f} MW")
    if not reference["solved"]:
        print("  no MTD set-points: this dispatch is the no-MTD reference (MTD cost 0)")
    elif reference["objective"] is None:
        print(f"  no-MTD reference (D-FACTS at x0, BES idle) failed: {reference['error']}")
    else:
        pct = reference["mtd_cost_pct"]
        share = f" ({pct:+.3f} %)" if math.isfinite(pct) else ""
        print(f"  no-MTD reference (D-FACTS at x0, BES idle; same loads, export, SOC) "
              f"{reference['objective']:.6f} $/h: MTD costs {reference['mtd_cost']:+.6f} $/h"
              f"{share}; with penalties {reference['mtd_total_cost']:+.4f} $/h")
        if any(p != 0 for p in res.bes.p_mw):
            print("  (a BES discharge displaces generation: its energy is priced at its wear "
                  "only)")
    print(f"  {'gen row':>7} {'bus':>5} {'Pg (MW)':>10}")
    for k, pg in enumerate(res.pg):
        print(f"  {k + 1:>7d} {int(case.gen[k, 0]):>5d} {pg:>10.3f}")
    if len(res.bes.bus):
        print(f"  {'BES bus':>7} {'asked':>8} {'dispatched':>10} {'moved':>8} {'SOC next':>9}")
        b = res.bes
        for i in range(len(b.bus)):
            print(f"  {b.bus[i]:>7d} {b.setpoint_mw[i]:>8.3f} {b.p_mw[i]:>10.3f} "
                  f"{b.deviation_mw[i]:>8.3f} {b.soc_next_mwh[i]:>9.3f}")
    if ac is not None:
        state = "converged" if ac.converged else f"DID NOT CONVERGE (mismatch {ac.mismatch:.2e})"
        rated = math.isfinite(ac.max_loading_pct)      # NaN: no branch has a rateA
        loading = f"max loading {ac.max_loading_pct:.1f}%" if rated else "no thermal ratings"
        print(f"  AC check: {state}; V in [{ac.vm_min:.4f}, {ac.vm_max:.4f}] p.u., {loading}, "
              f"losses {ac.losses_mw:.3f} MW, slack bus {ac.slack_bus} moved "
              f"{ac.slack_shift_mw:+.3f} MW")
        limits = ac.describe_voltage_limits() + (" or 100% loading" if rated else "")
        if ac.violations:
            print(f"  {len(ac.violations)} violation(s) of {limits}:")
            for v in ac.violations[:20]:
                print(f"    {v.kind:<13} {v.element:<11} {v.value:.4f} (limit {v.limit:g})")
            if len(ac.violations) > 20:
                print(f"    ... and {len(ac.violations) - 20} more (see --json)")
        else:
            print(f"  no violations of {limits}")


def _print_setpoints(sp: dict) -> None:
    """The applied set-points: D-FACTS lines with their ends, BES units, the export."""
    if sp["dfacts"]:
        print(f"  {'D-FACTS':>7} {'from':>5} {'to':>5} {'x0 (p.u.)':>10} {'dx':>8} "
              f"{'x (p.u.)':>10}")
        for d in sp["dfacts"]:
            print(f"  {d['branch']:>7d} {d['from_bus']:>5d} {d['to_bus']:>5d} {d['x0']:>10.5f} "
                  f"{d['dx']:>+8.3f} {d['x']:>10.5f}")
    else:
        print("  D-FACTS: none")
    if sp["bes"]:
        for u in sp["bes"]:
            print(f"  BES at bus {u['bus']}: set-point {u['setpoint_mw']:+.3f} MW (+ discharge), "
                  f"SOC {u['soc_mwh']:.3f} of {u['e_mwh']:g} MWh, limit {u['p_max_mw']:g} MW")
    else:
        print("  BES: none")
    e = sp["export"]
    mode = "islanded (no upstream import)" if sp["islanded"] else "grid-connected"
    print(f"  export: {e['mw']:+.3f} MW at bus {e['bus']}; {mode}" if e else
          f"  export: none; {mode}")


def add_parsers(sub) -> None:
    pf = sub.add_parser("pf", help="AC power flow (Newton-Raphson), MATPOWER runpf defaults",
                        description="AC power flow with MATPOWER's runpf defaults: start from "
                                    "the case's voltages, generator set-points from the case, "
                                    "no Q-limit enforcement unless asked.")
    pf.add_argument("case", metavar="CASE",
                    help="a bundled case (case30, case118) or a MATPOWER .m file")
    pf.add_argument("--json", action="store_true", help="print one JSON object")
    pf.add_argument("--enforce-q-limits", action="store_true",
                    help="convert generators that hit a Q limit to PQ and re-solve")
    pf.add_argument("--tol", type=finite_float, default=1e-8, help="max mismatch, p.u. (1e-8)")
    pf.add_argument("--max-iter", type=int, default=10, help="Newton iterations (10)")
    pf.set_defaults(func=cmd_pf)

    op = sub.add_parser(
        "opf", help="single-step OPF with MTD set-points, AC-checked",
        description="Solve one OPF with moving-target-defence set-points (D-FACTS reactances, "
                    "BES set-points, a boundary export, islanding) and check the dispatch with "
                    "an AC power flow. Shedding and line overloads are soft (priced); the "
                    "result shows them.",
        epilog="Example: brfed opf case30 --dfacts 10=0.1,15=-0.2 --bes 10=1.5 --export 22=5")
    op.add_argument("case", metavar="CASE",
                    help="a bundled case (case30, case118) or a MATPOWER .m file")
    op.add_argument("--formulation", choices=("dc", "socp"), default="dc",
                    help="dc (B-theta QP) or socp (Jabr W-space relaxation); default dc")
    op.add_argument("--solver", default=None,
                    help="cvxpy solver name (default: for dc OSQP when every dispatchable "
                         "generator's cost is strictly quadratic, CLARABEL otherwise; for socp "
                         "CLARABEL)")
    op.add_argument("--dfacts", metavar="BR=DX,...",
                    help="D-FACTS changes: BR the 1-based branch row, DX the reactance change "
                         "as a fraction of x0 (x = x0 (1 + DX))")
    op.add_argument("--bes", metavar="BUS=MW,...",
                    help="BES units at these buses with set-points in MW (+ discharge)")
    op.add_argument("--bes-mwh", type=finite_float, default=10.0,
                    help="BES energy rating, MWh (10)")
    op.add_argument("--bes-pmax", type=finite_float, default=3.0, help="BES power limit, MW (3)")
    op.add_argument("--soc", type=finite_float, default=0.5,
                    help="BES state of charge at the start, fraction of rating (0.5)")
    op.add_argument("--dt", type=finite_float, default=0.5, help="step length in hours (0.5)")
    op.add_argument("--export", metavar="BUS=MW",
                    help="net export at the boundary bus, MW (a load there; negative imports)")
    op.add_argument("--islanded", action="store_true",
                    help="upstream grid unavailable: no import at the slack bus")
    op.add_argument("--v-band", metavar="LO,HI", type=voltage_band, default=None,
                    help="one voltage band (p.u.) for every bus in the AC check and the SOCP, "
                         "e.g. 0.94,1.06 (default: each bus's VMIN/VMAX from the case)")
    op.add_argument("--plot", metavar="PNG",
                    help="draw the AC check's voltage profile and branch loadings to this file")
    op.add_argument("--json", action="store_true", help="print one JSON object")
    op.set_defaults(func=cmd_opf)
