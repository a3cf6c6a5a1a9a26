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
             qd_mvar: np.ndarray | None = None, export_mw: float | None = None) -> ACCheck:
    """Run the AC power flow for ``result``'s dispatch and report limits and violations.

    ``v0`` (complex bus voltages, e.g. the previous step's solution) warm-starts the Newton
    iterations; generator buses still start at their voltage set-points. ``pd_mw`` and
    ``qd_mvar`` (both or neither, every bus) replace the OPF's loads net of its shedding, and
    ``export_mw`` its boundary export (see the module docstring). Raises
    :class:`~gridopt.errors.NetworkError` (a ``ValueError``) for inconsistent overrides and
    when islanded operation leaves no generator to be the AC slack.
    """
    net, base = opf.net, opf.base
    pf = opf.acpf
    pg = result.pg[net.gen_rows] / base
    if (pd_mw is None) != (qd_mvar is None):
        raise NetworkError("pass both pd_mw and qd_mvar, or neither")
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
