"""AC power-flow check of an OPF dispatch.

The OPF's generator active powers become the power flow's set-points; the slack generator
takes whatever the losses (DC OPF: all of them; SOCP: the relaxation error) require. Voltage
set-points are the case's ``Vg`` for a DC dispatch and the OPF's ``sqrt(w)`` for an SOCP one.
Loads are the OPF's (shed load removed at constant power factor, the boundary export added,
BES net output injected at its bus). When islanded, the upstream generators are off and the
in-service local generator with the largest ``Pmax`` becomes the slack (ties: first listed).

The loads and the export can be overridden: an operator dispatches on the loads it believes,
and ``pd_mw``, ``qd_mvar`` (the loads actually served, shedding already applied) and
``export_mw`` (the tie exchange that actually flows) then give the physics of that dispatch —
the slack covering whatever the belief got wrong.

Voltage limits are per bus: the case's ``VMIN``/``VMAX`` (case30's differ between buses, 1.05
and 1.1 p.u. upper limits), or one band on every bus when the OPF was built with ``v_band``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from gridopt import idx
from gridopt.errors import NetworkError
from gridopt.opf.result import ACCheck, OPFResult, Violation

if TYPE_CHECKING:
    from gridopt.opf.base import OPFModel


def ac_check(opf: OPFModel, result: OPFResult, *, tol: float = 1e-8, max_iter: int = 20,
             v0: np.ndarray | None = None, pd_mw: np.ndarray | None = None,
             qd_mvar: np.ndarray | None = None, export_mw: float | None = None,
             fast: bool = True) -> ACCheck:
    """Run the AC power flow for ``result``'s dispatch and report limits and violations.

    ``v0`` (complex bus voltages, e.g. the previous step's solution) warm-starts the Newton
    iterations; generator buses still start at their voltage set-points. ``pd_mw`` and
    ``qd_mvar`` (both or neither, every bus) replace the OPF's loads net of its shedding, and
    ``export_mw`` its boundary export (see the module docstring). Raises
    :class:`~gridopt.errors.NetworkError` (a ``ValueError``) for inconsistent overrides and
    when islanded operation leaves no generator to be the AC slack.

    ``fast`` (the default) runs :meth:`~gridopt.powerflow.ACPowerFlow.check`, the power flow
    reduced to what the check reads, with the per-network selections cached; ``fast=False``
    the general :meth:`~gridopt.powerflow.ACPowerFlow.solve` and its result arrays (the
    reference path: the same numbers, tested to be equal).
    """
    if (pd_mw is None) != (qd_mvar is None):
        raise NetworkError("pass both pd_mw and qd_mvar, or neither")
    if fast and pd_mw is not None and result.vm is None and result.qg is None:
        out = _fast_entry(opf, result, tol, max_iter, v0, pd_mw, qd_mvar, export_mw)
        if out is not None:
            return out
    net, base = opf.net, opf.base
    pf = opf.acpf
    pg = result.pg[net.gen_rows] / base
    if pd_mw is not None:
        pd = np.asarray(pd_mw, float) / base
        qd = np.asarray(qd_mvar, float) / base
        if pd.shape != (net.n_bus,) or qd.shape != (net.n_bus,):
            raise NetworkError(f"pd_mw and qd_mvar need {net.n_bus} entries")
    else:
        pd = opf._get(opf.p_pd).copy()
        qd = opf._get(opf.p_qd).copy()
        shed = result.shed_mw / base
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(pd > 0, shed / pd, 0.0)
        pd = pd - shed
        qd = qd * (1.0 - frac)
    export = result.export_mw if export_mw is None else float(export_mw)
    if opf.boundary_index is not None:
        pd[opf.boundary_index] += export / base
    if len(opf.bes):
        np.add.at(pd, opf.bes_bus, -result.bes.p_mw / base)
    _, qg0, vg = net.gen_setpoints()          # once: the solve would read them again
    if result.vm is not None:
        vg = result.vm[net.gen_bus]
    gen_on = np.ones(net.n_gen, bool)
    ref_gen = None
    if result.islanded and opf.upstream.size:
        gen_on[opf.upstream] = False
        ref_gen = opf.island_slack
    if ref_gen is None and not gen_on.any():
        rows = ", ".join(str(int(r) + 1) for r in net.gen_rows[opf.upstream])
        raise NetworkError("the AC check of an islanded dispatch needs a local generator as "
                           "its slack, but every in-service generator is an upstream one (gen "
                           f"rows {rows}); the DC dispatch is available with ac_check=False")
    qg = result.qg[net.gen_rows] / base if result.qg is not None else qg0
    if fast and pf.check_supported(gen_on, ref_gen):
        return _fast_check(opf, result, pf, pg, qg, vg, pd, qd, gen_on, ref_gen, tol,
                           max_iter, v0)
    out = pf.solve(pg=pg, qg=qg, vg=vg, pd=pd, qd=qd, x=result.reactance, gen_on=gen_on,
                   ref_gen=ref_gen, tol=tol, max_iter=max_iter, v0=v0)
    loading = out.loading_pct(net.case)
    loading[opf.out_of_service_rows] = np.nan
    vmin, vmax = opf.vmin, opf.vmax           # per bus: the case's VMIN/VMAX or the v_band
    live = net.types != idx.NONE
    vm = out.vm
    bus_no = net.case.bus_numbers
    violations = [Violation("voltage_low", f"bus {bus_no[i]}", float(vm[i]), float(vmin[i]))
                  for i in np.flatnonzero(live & (vm < vmin))]
    violations += [Violation("voltage_high", f"bus {bus_no[i]}", float(vm[i]), float(vmax[i]))
                   for i in np.flatnonzero(live & (vm > vmax))]
    violations += [Violation("overload", f"branch {r + 1}", float(loading[r]), 100.0)
                   for r in np.flatnonzero(np.nan_to_num(loading) > 100.0)]
    slack_bus = int(np.flatnonzero(bus_no == out.slack_bus)[0])
    slack_gen = np.flatnonzero((net.gen_bus == slack_bus) & gen_on)
    slack_row = net.gen_rows[slack_gen[0]] if slack_gen.size else None
    slack_pg = float(out.pg[slack_row]) if slack_row is not None else float("nan")
    shift = slack_pg - float(result.pg[slack_row]) if slack_row is not None else float("nan")
    return ACCheck(v=out.v, converged=out.converged, iterations=out.iterations,
                   mismatch=out.mismatch,
                   vm=vm, va_deg=out.va_deg, loading_pct=loading, vm_min=float(vm[live].min()),
                   vm_max=float(vm[live].max()),
                   max_loading_pct=float(np.nanmax(loading)) if np.isfinite(loading).any()
                   else float("nan"),
                   losses_mw=out.losses_mw, slack_bus=out.slack_bus, slack_pg_mw=slack_pg,
                   slack_shift_mw=shift, v_band=opf.v_band, vmin_limit=vmin, vmax_limit=vmax,
                   violations=violations)


def _fast_entry(opf: OPFModel, result: OPFResult, tol: float, max_iter: int,
                v0: np.ndarray | None, pd_mw: np.ndarray, qd_mvar: np.ndarray,
                export_mw: float | None) -> ACCheck | None:
    """:func:`ac_check` of a DC dispatch with the loads given, its inputs prepared with the
    per-OPF constants (generator availability and slack per islanding state, whether the BES
    buses are distinct): the general path's numbers. None where that path must decide (an
    islanded dispatch without a local slack, an availability :meth:`check` cannot report)."""
    net, base = opf.net, opf.base
    c = _constants(opf)
    lay_key = bool(result.islanded and opf.upstream.size)
    entry = c["layouts"].get(lay_key)
    if entry is None:
        gen_on = np.ones(net.n_gen, bool)
        ref_gen = None
        if lay_key:
            gen_on[opf.upstream] = False
            ref_gen = opf.island_slack
        ok = (ref_gen is not None or gen_on.any()) and opf.acpf.check_supported(gen_on, ref_gen)
        entry = c["layouts"][lay_key] = (gen_on, ref_gen, ok)
    gen_on, ref_gen, ok = entry
    if not ok:
        return None
    pd = np.asarray(pd_mw, float) / base
    qd = np.asarray(qd_mvar, float) / base
    if pd.shape != (net.n_bus,) or qd.shape != (net.n_bus,):
        raise NetworkError(f"pd_mw and qd_mvar need {net.n_bus} entries")
    export = result.export_mw if export_mw is None else float(export_mw)
    if opf.boundary_index is not None:
        pd[opf.boundary_index] += export / base
    if len(opf.bes):
        if c["bes_distinct"]:            # pd - x is pd + (-x): add.at's numbers
            pd[opf.bes_bus] -= result.bes.p_mw / base
        else:
            np.add.at(pd, opf.bes_bus, -result.bes.p_mw / base)
    gen = net.case.gen
    vg = gen[net.gen_rows, idx.VG]
    qg = gen[net.gen_rows, idx.QG] / base
    pg = result.pg[net.gen_rows] / base
    return _fast_check(opf, result, opf.acpf, pg, qg, vg, pd, qd, gen_on, ref_gen, tol,
                       max_iter, v0)


def _fast_check(opf: OPFModel, result: OPFResult, pf, pg: np.ndarray, qg: np.ndarray,
                vg: np.ndarray, pd: np.ndarray, qd: np.ndarray, gen_on: np.ndarray,
                ref_gen: int | None, tol: float, max_iter: int,
                v0: np.ndarray | None) -> ACCheck:
    """:func:`ac_check` on :meth:`ACPowerFlow.check` and per-OPF constants cached on first
    use (the same numbers as the general path)."""
    net = opf.net
    c = _constants(opf)
    lay = pf._check_layout(gen_on, ref_gen)
    core = pf.check(pg=pg, qg=qg, vg=vg, pd=pd, qd=qd, x=result.reactance, gen_on=gen_on,
                    ref_gen=ref_gen, tol=tol, max_iter=max_iter, v0=v0, layout=lay)
    v = core.v
    pos = c["rated_pos"]
    loading = np.full(net.case.n_branch, np.nan)
    sf, st = core.sf[pos], core.st[pos]
    # hypot, as PowerFlowResult.loading_pct (numpy's complex abs may differ in the last bit)
    loading[c["rated_rows"]] = 100.0 * np.maximum(np.hypot(sf.real, sf.imag),
                                                  np.hypot(st.real, st.imag)) / c["rated_rate"]
    vm = np.abs(v)
    vmin, vmax = opf.vmin, opf.vmax
    live = c["live"]
    bus_no = c["bus_no"]
    low = vm < vmin
    high = vm > vmax
    over = loading > 100.0                    # NaN (unrated, out of service) compares False
    violations = []
    if low.any() or high.any() or over.any():
        violations = [Violation("voltage_low", f"bus {bus_no[i]}", float(vm[i]),
                                float(vmin[i])) for i in np.flatnonzero(live & low)]
        violations += [Violation("voltage_high", f"bus {bus_no[i]}", float(vm[i]),
                                 float(vmax[i])) for i in np.flatnonzero(live & high)]
        violations += [Violation("overload", f"branch {r + 1}", float(loading[r]), 100.0)
                       for r in np.flatnonzero(over)]
    if lay.report_gen >= 0:
        slack_pg = core.slack_pg * net.base_mva
        shift = slack_pg - float(result.pg[net.gen_rows[lay.report_gen]])
    else:
        slack_pg = shift = float("nan")
    vm_live = vm if c["all_live"] else vm[live]
    rated = loading[c["rated_rows"]]
    top = float(rated.max()) if rated.size else float("nan")
    if top != top:                           # a NaN among them: nanmax, as the general path
        top = float(np.nanmax(rated)) if np.isfinite(rated).any() else float("nan")
    return ACCheck(v=v, converged=core.converged, iterations=core.iterations,
                   mismatch=core.mismatch, vm=vm, va_deg=np.rad2deg(np.angle(v)),
                   loading_pct=loading, vm_min=float(vm_live.min()),
                   vm_max=float(vm_live.max()), max_loading_pct=top,
                   losses_mw=float(np.sum(core.sf.real + core.st.real)),
                   slack_bus=int(bus_no[core.slack]), slack_pg_mw=float(slack_pg),
                   slack_shift_mw=float(shift), v_band=opf.v_band, vmin_limit=vmin,
                   vmax_limit=vmax, violations=violations)


def _constants(opf: OPFModel) -> dict:
    """The AC check's per-OPF constants: rated in-service branches (positions, case rows,
    ratings), live buses, bus numbers."""
    c = opf.__dict__.get("_accheck_constants")
    if c is None:
        net = opf.net
        rate = net.case.branch[net.branch_rows, idx.RATE_A]
        pos = np.flatnonzero(rate > 0)
        live = net.types != idx.NONE
        c = {"rated_pos": pos, "rated_rows": net.branch_rows[pos], "rated_rate": rate[pos],
             "live": live, "all_live": bool(live.all()), "bus_no": net.case.bus_numbers,
             "bes_distinct": np.unique(opf.bes_bus).size == len(opf.bes_bus), "layouts": {}}
        opf.__dict__["_accheck_constants"] = c
    return c
