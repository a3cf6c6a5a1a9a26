"""AC (Newton-Raphson, polar) and DC power flow.

:class:`NewtonRaphson` builds, once per network and bus-type split, the sparsity pattern of the
power-flow Jacobian and a gather index that fills its value array straight from the values of
``dS/dVa`` and ``dS/dVm`` on the ``Ybus`` pattern; every iteration then costs a handful of
vector operations and one sparse LU. :func:`run_ac_pf` adds MATPOWER's ``runpf`` semantics
(start from the case's voltages, generator set-points, optional Q-limit enforcement, the slack
taking the losses) and returns a :class:`PowerFlowResult`. Non-convergence is a result
(``converged=False`` with the final mismatch), never an exception: a singular Jacobian (a zero
voltage magnitude, an island without a reference) or an iterate that overflows ends the
iterations with the last finite iterate (mismatch ``inf`` if even the start's is not finite).
:func:`run_dc_pf` is MATPOWER's ``dcpf`` with every reference bus fixed; a system it cannot
solve (an island without a reference bus, an overflow) raises
:class:`~gridopt.errors.NetworkError` rather than returning NaN.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from gridopt import idx
from gridopt.cases.case import Case
from gridopt.errors import NetworkError
from gridopt.network import Admittances, BusTypes, Network, bus_types
from gridopt.sparse_util import matvec

if TYPE_CHECKING:
    from gridopt.fastlu import FixedPatternLU


class NewtonRaphson:
    """Polar Newton-Raphson for one network and one (ref, pv, pq) split.

    The Jacobian ``[[dP/dVa, dP/dVm], [dQ/dVa, dQ/dVm]]`` (rows P at pv+pq, Q at pq; columns
    Va at pv+pq, Vm at pq) has the pattern of ``Ybus`` restricted to those rows and columns;
    it is laid out in CSC once, with a gather index that fills its values straight from
    ``dS/dVa`` and ``dS/dVm`` on the ``Ybus`` pattern. With ``fast_lu`` (the default) the
    iterations run in :mod:`gridopt.fastnewton` with :class:`~gridopt.fastlu.FixedPatternLU`
    (symbolic work done once) and fall back to SuperLU with partial pivoting whenever a diagonal
    pivot is too small; without it they run in numpy with SuperLU, and numba is not loaded.
    """

    def __init__(self, network: Network, types: BusTypes, *, fast_lu: bool = True) -> None:
        self.net, self.types = network, types
        nb = network.n_bus
        pvpq = np.r_[types.pv, types.pq]
        self.pvpq, self.pq = pvpq, types.pq
        npvpq, npq = pvpq.size, types.pq.size
        self.n = npvpq + npq
        map1 = np.full(nb, -1)
        map1[pvpq] = np.arange(npvpq)
        map2 = np.full(nb, -1)
        map2[types.pq] = np.arange(npq)
        r, c = network.ybus_rows, network.ybus_cols
        nnz = r.size
        # four blocks: source offsets into [Re dSdVa, Re dSdVm, Im dSdVa, Im dSdVm]
        blocks = []
        for rmap, roff, cmap, coff, src in ((map1, 0, map1, 0, 0), (map1, 0, map2, npvpq, 1),
                                             (map2, npvpq, map1, 0, 2),
                                             (map2, npvpq, map2, npvpq, 3)):
            keep = (rmap[r] >= 0) & (cmap[c] >= 0)
            blocks.append((rmap[r[keep]] + roff, cmap[c[keep]] + coff,
                           np.flatnonzero(keep) + src * nnz))
        jr = np.concatenate([b[0] for b in blocks])
        jc = np.concatenate([b[1] for b in blocks])
        src = np.concatenate([b[2] for b in blocks])
        order = np.lexsort((jr, jc))
        self._gather = src[order]
        self._indices = jr[order].astype(np.int32)
        self._indptr = np.r_[0, np.cumsum(np.bincount(jc, minlength=self.n))].astype(np.int32)
        self.lu: FixedPatternLU | None = None
        if fast_lu and self.n:
            # the compiled LU and loop are imported here, not with the module: a solver built
            # with fast_lu=False (a one-shot power flow) never imports numba
            from gridopt import fastlu
            if fastlu.AVAILABLE:
                self.lu = fastlu.FixedPatternLU(self._indptr.astype(np.int64),
                                                self._indices.astype(np.int64), self.n)
        self.fallbacks = 0            # factorisations that needed SuperLU's pivoting
        self.compiled_loop = True     # iterate in gridopt.fastnewton while no pivoting is needed

    def jacobian_values(self, ybus: sp.csr_matrix, v: np.ndarray, ibus: np.ndarray) -> np.ndarray:
        """Values of the Jacobian at ``v`` in the fixed CSC order."""
        r, c, y = self.net.ybus_rows, self.net.ybus_cols, ybus.data
        vabs = np.abs(v)
        # 1/|V|, 0 at a zero magnitude (its dS/dVm column is then 0: a singular Jacobian,
        # reported as non-convergence, as MATPOWER's would be, not a division by zero)
        inv = np.divide(1.0, vabs, out=np.zeros(vabs.size), where=vabs > 0)
        a = v[r] * np.conj(y * v[c])
        dva = -1j * a
        dvm = a * inv[c]
        d = self.net.ybus_diag
        vi = np.conj(ibus)
        dva[d] += 1j * v * vi
        dvm[d] += vi * v * inv
        return np.concatenate([dva.real, dvm.real, dva.imag, dvm.imag])[self._gather]

    def jacobian(self, ybus: sp.csr_matrix, v: np.ndarray, ibus: np.ndarray) -> sp.csc_matrix:
        """The Jacobian at ``v`` as a CSC matrix."""
        return sp.csc_matrix((self.jacobian_values(ybus, v, ibus), self._indices, self._indptr),
                             shape=(self.n, self.n))

    def _solve_linear(self, vals: np.ndarray, rhs: np.ndarray, *,
                      pivoting: bool = False) -> np.ndarray:
        if not pivoting and self.lu is not None and self.lu.factor(vals):
            return self.lu.solve(rhs)
        self.fallbacks += 1
        jac = sp.csc_matrix((vals, self._indices, self._indptr), shape=(self.n, self.n))
        return spla.splu(jac, permc_spec="COLAMD").solve(rhs)

    def solve(self, ybus: sp.csr_matrix, sbus: np.ndarray, v0: np.ndarray, *, tol: float = 1e-8,
              max_iter: int = 10) -> tuple[np.ndarray, bool, int, float]:
        """Iterate from ``v0`` until ``max|mismatch| <= tol`` (p.u.).

        Returns ``(V, converged, iterations, final mismatch)``. A singular Jacobian or a
        non-finite iterate ends the loop unconverged, with the last finite iterate and its
        mismatch (``inf`` if even the start's mismatch is not finite). A step taken with the
        diagonal-pivot LU that fails to reduce the mismatch is recomputed with SuperLU's
        partial pivoting (a guard against an inaccurate factorisation near voltage collapse).
        """
        v = v0.astype(complex).copy()
        if self.lu is not None and self.compiled_loop:
            # imported with the LU in __init__; looked up here rather than kept on self (a
            # module attribute would make the solver unpicklable)
            from gridopt import fastlu, fastnewton
            if fastnewton.newton is not None:
                lu = self.lu
                status, it, norm = fastnewton.newton(
                    ybus.indptr, ybus.indices, ybus.data, self.net.ybus_rows,
                    self.net.ybus_diag, v, np.asarray(sbus, complex), self.pvpq, self.pq,
                    self._gather, lu.order, lu.perm, lu.a_indptr, lu.a_indices, lu.l_indptr,
                    lu.l_indices, lu.l_data, lu.u_indptr, lu.u_indices, lu.u_data, lu.work,
                    fastlu.PIVOT_RTOL, tol, max_iter, fastnewton.STEP_RTOL)
                if status == fastnewton.DONE:
                    return v, norm <= tol, it, norm
                if status == fastnewton.NOT_FINITE:
                    return v, False, it, np.inf
                # a refused pivot or a step that did not help: finish with partial pivoting
                return self._iterate(ybus, sbus, v, tol, max_iter, it, pivot_first=True)
        return self._iterate(ybus, sbus, v, tol, max_iter, 0)

    def _iterate(self, ybus: sp.csr_matrix, sbus: np.ndarray, v: np.ndarray, tol: float,
                 max_iter: int, it: int, *, pivot_first: bool = False
                 ) -> tuple[np.ndarray, bool, int, float]:
        """The Python loop (numpy and SuperLU), from ``it`` iterations already done."""
        vm, va = np.abs(v), np.angle(v)
        pvpq, pq, npvpq = self.pvpq, self.pq, self.pvpq.size

        def mismatch(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
            ibus = ybus @ v
            mis = v * np.conj(ibus) - sbus
            f = np.concatenate([mis.real[pvpq], mis.imag[pq]])
            return ibus, f, (float(np.max(np.abs(f))) if f.size else 0.0)

        with np.errstate(all="ignore"):
            ibus, f, norm = mismatch(v)
        if not np.isfinite(norm):
            return v, False, it, np.inf
        while norm > tol and it < max_iter:
            it += 1
            vals = self.jacobian_values(ybus, v, ibus)
            for pivoting in ((True,) if pivot_first else (False, True)):
                pivot_first = False
                try:
                    dx = self._solve_linear(vals, -f, pivoting=pivoting)
                except RuntimeError:          # SuperLU: exactly singular
                    return v, False, it, norm
                va_new, vm_new = va.copy(), vm.copy()
                va_new[pvpq] += dx[:npvpq]
                vm_new[pq] += dx[npvpq:]
                with np.errstate(all="ignore"):
                    v_new = vm_new * np.exp(1j * va_new)
                    ibus_new, f_new, norm_new = mismatch(v_new)
                if pivoting or self.lu is None or norm_new < norm:
                    break
            if not np.isfinite(norm_new):     # overflow: keep the last finite iterate
                return v, False, it, norm
            va, vm, v, ibus, f, norm = va_new, vm_new, v_new, ibus_new, f_new, norm_new
        return v, norm <= tol, it, norm


@dataclass
class PowerFlowResult:
    """Outcome of an AC power flow, in MATPOWER units (MW, MVAr, degrees) unless noted.

    ``converged`` is False when the iteration limit was hit or the Jacobian became singular;
    the other fields then hold the last iterate, and ``mismatch`` (p.u., max norm) says how far
    it was from a solution.
    """

    converged: bool
    iterations: int
    mismatch: float
    bus: np.ndarray              # MATPOWER bus numbers
    vm: np.ndarray               # p.u.
    va_deg: np.ndarray
    pg: np.ndarray               # MW per case gen row (0 for out-of-service)
    qg: np.ndarray               # MVAr per case gen row
    pf: np.ndarray               # MW at the from end, per case branch row (0 if out)
    qf: np.ndarray
    pt: np.ndarray
    qt: np.ndarray
    losses_mw: float
    v: np.ndarray = field(repr=False)          # complex voltages, p.u.
    q_limited: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    q_limit_infeasible: bool = False   # every generator ended at a Q limit (MATPOWER: failure)
    slack_bus: int = -1          # MATPOWER number of the (final) reference bus

    def loading_pct(self, case: Case) -> np.ndarray:
        """Per case branch row: ``100 * max(|Sf|, |St|) / rateA`` (NaN where rateA = 0)."""
        sf = np.hypot(self.pf, self.qf)
        st = np.hypot(self.pt, self.qt)
        rate = case.branch[:, idx.RATE_A]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(rate > 0, 100.0 * np.maximum(sf, st) / rate, np.nan)


class ACPowerFlow:
    """AC power flow of one network, with the Newton-Raphson layout cached per bus-type split.

    ``solve`` takes generator set-points and loads (p.u., in-service order) and optionally new
    reactances; nothing but value arrays is recomputed between calls with the same bus types.

    ``compiled`` chooses the Newton loop of :meth:`solve` (it is ``NewtonRaphson``'s
    ``fast_lu``): numba's (:mod:`gridopt.fastnewton` with the fixed-pattern LU, 4-7x faster per
    solve) or numpy's with SuperLU. A process that loads numba and the cached kernels for the
    compiled loop spends 0.6-0.9 s more CPU, more than that loop saves in a process that
    solves once (``benchmarks/bench_cli.py``: case30, case118, case2869pegase and
    case9241pegase): ``brfed pf`` uses ``compiled=False``. The two loops take the same
    iterations and agree to within 1e-12 p.u. ``compiled`` selects the Newton loop only:
    :meth:`check` (the OPF's AC check, a hot path) also computes its branch flows with the
    compiled mat-vec kernel, which loads numba either way.
    """

    def __init__(self, network: Network, *, compiled: bool = True) -> None:
        self.net = network
        self.compiled = compiled
        self._nr: dict[tuple, NewtonRaphson] = {}
        self._types: dict[tuple, BusTypes] = {}
        self._masks: dict[tuple, np.ndarray] = {}
        self._layouts: dict[tuple, _CheckLayout] = {}
        self._adm = Admittances(network)

    def _solver(self, types: BusTypes) -> NewtonRaphson:
        key = (types.ref.tobytes(), types.pv.tobytes())
        if key not in self._nr:
            self._nr[key] = NewtonRaphson(self.net, types, fast_lu=self.compiled)
        return self._nr[key]

    def _with_reference(self, on: np.ndarray, ref_gen: int | None
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Bus types and generator status with generator ``ref_gen`` (if given) as the
        reference: the case's REF bus becomes PV and ``ref_gen``'s bus REF, and it is on.
        ``on`` is modified in place."""
        types = self.net.types.copy()
        if ref_gen is not None:
            types[types == idx.REF] = idx.PV
            types[self.net.gen_bus[ref_gen]] = idx.REF
            on[ref_gen] = True
        return types, on

    def _bus_types(self, types: np.ndarray, on: np.ndarray) -> BusTypes:
        key = (types.tobytes(), on.tobytes())
        if key not in self._types:
            self._types[key] = bus_types(types, self.net.gen_bus[on])
        return self._types[key]

    def _at_pv_ref(self, bt: BusTypes) -> np.ndarray:
        """Bool per in-service generator: is its bus a PV or reference bus (cached)."""
        key = (bt.ref.tobytes(), bt.pv.tobytes())
        mask = self._masks.get(key)
        if mask is None:
            mask = self._masks[key] = np.isin(self.net.gen_bus, np.r_[bt.pv, bt.ref])
        return mask

    def _admittance(self, x: np.ndarray | None) -> tuple[sp.csr_matrix, ...]:
        """``(Ybus, Yf, Yt)`` for reactances ``x``: only the entries of branches whose
        reactance changed since the last call are recomputed (:class:`Admittances`)."""
        a = self._adm
        a.set(x)
        return a.ybus, a.yf, a.yt

    def _check_layout(self, gen_on: np.ndarray, ref_gen: int | None) -> _CheckLayout:
        key = (gen_on.tobytes(), ref_gen)
        lay = self._layouts.get(key)
        if lay is not None:
            return lay
        net = self.net
        types, on = self._with_reference(gen_on.copy(), ref_gen)
        bt = self._bus_types(types, on)
        at = self._at_pv_ref(bt)
        ctrl = np.flatnonzero(on & at)
        slack = int(bt.ref[0])
        here = ctrl[net.gen_bus[ctrl] == slack]
        asked = np.flatnonzero((net.gen_bus == slack) & gen_on)
        report = int(asked[0]) if asked.size else -1
        lay = _CheckLayout(bt=bt, nr=self._solver(bt), on_idx=np.flatnonzero(on),
                           gen_bus_on=net.gen_bus[on], ctrl_bus=net.gen_bus[ctrl],
                           ctrl_gen=ctrl, slack=slack, slack_others=here[1:],
                           has_slack_gen=bool(here.size), report_gen=report,
                           reports_slack=bool(here.size) and report == int(here[0]))
        self._layouts[key] = lay
        return lay

    def check_supported(self, gen_on: np.ndarray, ref_gen: int | None = None) -> bool:
        """Whether :meth:`check` reports the slack output for this availability exactly as
        :meth:`solve` does (not when ``ref_gen`` is switched off in ``gen_on`` and another
        generator shares its bus: :func:`~gridopt.opf.accheck.ac_check` then takes the
        general path)."""
        lay = self._check_layout(np.asarray(gen_on, bool), ref_gen)
        return lay.reports_slack or lay.report_gen < 0

    def check(self, *, pg: np.ndarray, qg: np.ndarray, vg: np.ndarray, pd: np.ndarray,
              qd: np.ndarray, x: np.ndarray | None, gen_on: np.ndarray,
              ref_gen: int | None = None, tol: float = 1e-8, max_iter: int = 10,
              v0: np.ndarray | None = None, layout: _CheckLayout | None = None
              ) -> ACCheckCore:
        """:meth:`solve` without Q limits, reduced to what an OPF's AC check reads.

        The same arithmetic as :meth:`solve` (the same start, injections, Newton iterations,
        slack output and branch flows, to the last bit), with the bus types, solver and
        generator selections worked out once per ``(gen_on, ref_gen)`` and no per-case-row
        result arrays: a fraction of the call overhead of :meth:`solve` on small networks.
        ``layout`` is :meth:`_check_layout` of ``(gen_on, ref_gen)`` when the caller holds it.
        """
        net = self.net
        lay = layout if layout is not None else self._check_layout(np.asarray(gen_on, bool),
                                                                    ref_gen)
        ybus, yf, yt = self._admittance(x)
        if v0 is None:
            controls = np.zeros(net.n_gen, bool)
            controls[lay.ctrl_gen] = True
            v = net.initial_voltage(vg, controls)
        else:
            v = np.asarray(v0, complex).copy()
            cb = lay.ctrl_bus
            v[cb] = vg[lay.ctrl_gen] * np.exp(1j * np.angle(v[cb]))
        nb = net.n_bus
        on, gb = lay.on_idx, lay.gen_bus_on
        sbus = (np.bincount(gb, pg[on], nb) - pd) + 1j * (np.bincount(gb, qg[on], nb) - qd)
        v, converged, it, norm = lay.nr.solve(ybus, sbus, v, tol=tol, max_iter=max_iter)
        k = lay.slack
        if lay.reports_slack:
            sinj = v * np.conj(matvec(ybus, v))
            slack_pg = float(sinj.real[k] + pd[k] - pg[lay.slack_others].sum())
        else:
            slack_pg = float("nan")
        base = net.base_mva
        sf = v[net.f] * np.conj(matvec(yf, v)) * base
        st = v[net.t] * np.conj(matvec(yt, v)) * base
        return ACCheckCore(v=v, converged=converged, iterations=it, mismatch=norm, slack=k,
                           slack_pg=slack_pg, sf=sf, st=st)

    def solve(self, *, pg: np.ndarray | None = None, qg: np.ndarray | None = None,
              vg: np.ndarray | None = None, pd: np.ndarray | None = None,
              qd: np.ndarray | None = None, x: np.ndarray | None = None,
              v0: np.ndarray | None = None, gen_on: np.ndarray | None = None,
              ref_gen: int | None = None, enforce_q_limits: bool = False, tol: float = 1e-8,
              max_iter: int = 10) -> PowerFlowResult:
        """Run the power flow; any argument left ``None`` comes from the case.

        ``gen_on`` (bool per in-service generator) switches generators off for this solve;
        ``ref_gen`` makes that generator's bus the only reference (islanded operation).
        """
        net = self.net
        base = net.base_mva
        if pg is None or qg is None or vg is None:
            pg0, qg0, vg0 = net.gen_setpoints()
            pg = pg0 if pg is None else pg
            qg = qg0 if qg is None else qg
            vg = vg0 if vg is None else vg
        pg = np.asarray(pg, float)
        qg = np.array(qg, float)
        vg = np.asarray(vg, float)
        if pd is None or qd is None:
            pd0, qd0 = net.loads()
            pd = pd0 if pd is None else pd
            qd = qd0 if qd is None else qd
        pd = np.array(pd, float)
        qd = np.array(qd, float)
        on = np.ones(net.n_gen, bool) if gen_on is None else np.asarray(gen_on, bool).copy()
        ybus, yf, yt = self._admittance(x)
        types, on = self._with_reference(on, ref_gen)
        bt0 = self._bus_types(types, on)
        ref0 = int(bt0.ref[0])
        # generator set-points apply at voltage-controlled buses only (MATPOWER 8)
        controls = on & self._at_pv_ref(bt0)
        if v0 is None:
            v = net.initial_voltage(vg, controls)
        else:                   # a warm start: its angles, but the set-points' magnitudes
            v = np.asarray(v0, complex).copy()
            k = np.flatnonzero(controls)
            v[net.gen_bus[k]] = vg[k] * np.exp(1j * np.angle(v[net.gen_bus[k]]))
        va_ref0 = float(np.angle(v[ref0]))
        limited = np.zeros(net.n_gen, bool)
        q_infeasible = False
        total_it = 0
        while True:
            bt = self._bus_types(types, on)
            gb = net.gen_bus[on]
            sbus = (np.bincount(gb, pg[on], net.n_bus) - pd) \
                + 1j * (np.bincount(gb, qg[on], net.n_bus) - qd)
            v, converged, it, norm = self._solver(bt).solve(ybus, sbus, v, tol=tol,
                                                            max_iter=max_iter)
            total_it += it
            pg_out, qg_out = _gen_output(net, ybus, v, pg, qg, pd, qd, on, bt,
                                         self._at_pv_ref(bt))
            if not (enforce_q_limits and converged) or bt.pv.size == 0:
                break
            # MATPOWER's runpf: every violating generator is fixed at its limit at once, its
            # bus becomes PQ (a new reference is chosen if the reference bus was one of them)
            g = net.case.gen[net.gen_rows]
            qmax, qmin = g[:, idx.QMAX] / base, g[:, idx.QMIN] / base
            over = on & (qg_out > qmax + 1e-10)
            under = on & (qg_out < qmin - 1e-10)
            if not (over.any() or under.any()):
                break
            hit = over | under
            keeps = on & ~hit & self._at_pv_ref(bt)
            if not keeps.any():
                # MATPOWER: all generators at their Q limits, the system is infeasible
                q_infeasible, converged = True, False
                break
            qg_out[over], qg_out[under] = qmax[over], qmin[under]
            np.subtract.at(pd, net.gen_bus[hit], pg_out[hit])
            np.subtract.at(qd, net.gen_bus[hit], qg_out[hit])
            types[net.gen_bus[hit]] = idx.PQ
            on &= ~hit
            limited |= hit
            pg, qg = pg_out, qg_out
        if int(bt.ref[0]) != ref0:
            # the reference moved (Q limits): restore the original reference's angle
            va = np.angle(v)
            v = np.abs(v) * np.exp(1j * (va - va[ref0] + va_ref0))
        report = on | limited
        pg_all = np.zeros(net.case.n_gen)
        qg_all = np.zeros(net.case.n_gen)
        pg_all[net.gen_rows[report]] = pg_out[report] * base
        qg_all[net.gen_rows[report]] = qg_out[report] * base
        sf = v[net.f] * np.conj(yf @ v) * base
        st = v[net.t] * np.conj(yt @ v) * base
        n_br = net.case.n_branch
        flows = [np.zeros(n_br) for _ in range(4)]
        for arr, val in zip(flows, (sf.real, sf.imag, st.real, st.imag)):
            arr[net.branch_rows] = val
        return PowerFlowResult(
            converged=converged, iterations=total_it, mismatch=norm,
            bus=net.case.bus_numbers, vm=np.abs(v), va_deg=np.rad2deg(np.angle(v)),
            pg=pg_all, qg=qg_all, pf=flows[0], qf=flows[1], pt=flows[2], qt=flows[3],
            losses_mw=float(np.sum(sf.real + st.real)), v=v,
            q_limited=net.gen_rows[limited], q_limit_infeasible=q_infeasible,
            slack_bus=int(net.case.bus_numbers[bt.ref[0]]))


@dataclass
class _CheckLayout:
    """What :meth:`ACPowerFlow.check` needs of one generator availability and slack choice,
    worked out once: the bus types, the Newton solver, the voltage-controlling generators and
    the generators whose output the slack bus's balance leaves to its first one."""

    bt: BusTypes
    nr: NewtonRaphson
    on_idx: np.ndarray           # in-service generators switched on
    gen_bus_on: np.ndarray       # their buses
    ctrl_bus: np.ndarray         # buses of the voltage-controlling generators ...
    ctrl_gen: np.ndarray         # ... and those generators (MATPOWER's order: the last wins)
    slack: int                   # the (first) reference bus
    slack_others: np.ndarray     # on-generators at it after its first one
    has_slack_gen: bool
    # the generator the AC check reports as the slack's (the first one of ``gen_on`` at the
    # slack bus, -1: none), and whether it is the one whose output the balance sets
    report_gen: int
    reports_slack: bool


@dataclass
class ACCheckCore:
    """The power flow's answer as the AC check of a dispatch reads it (p.u. unless noted):
    the complex voltages, convergence, the slack bus (index) and its first generator's
    active output, and the complex branch flows at both ends in MVA per in-service branch."""

    v: np.ndarray
    converged: bool
    iterations: int
    mismatch: float
    slack: int
    slack_pg: float              # p.u.; NaN when no generator is on at the slack bus
    sf: np.ndarray               # MVA, in-service branch order
    st: np.ndarray


def _gen_output(net: Network, ybus: sp.csr_matrix, v: np.ndarray, pg: np.ndarray, qg: np.ndarray,
                pd: np.ndarray, qd: np.ndarray, on: np.ndarray, bt: BusTypes,
                at_pv_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Generator P and Q after a solve (MATPOWER's ``pfsoln``), p.u., in-service order.

    Q at PV and reference buses is split among the bus's generators in proportion to their Q
    ranges; the reference bus's first generator takes the P the others do not cover.
    """
    pg_out, qg_out = pg.copy(), qg.copy()
    sel = np.flatnonzero(on & at_pv_ref)
    if sel.size == 0:
        return pg_out, qg_out
    gbus = net.gen_bus[sel]
    sinj = v * np.conj(ybus @ v)
    q_each = sinj.imag[gbus] + qd[gbus]           # bus injection + local load
    count = np.bincount(gbus, minlength=net.n_bus)[gbus]
    q_each = q_each / count
    if sel.size > 1:
        g = net.case.gen[net.gen_rows[sel]]
        qmin, qmax = g[:, idx.QMIN] / net.base_mva, g[:, idx.QMAX] / net.base_mva
        # MATPOWER's finite proxy for infinite limits: the bus's |Qg| plus its finite limits
        proxy = np.abs(q_each) + np.where(np.isinf(qmax), 0.0, np.abs(qmax)) \
            + np.where(np.isinf(qmin), 0.0, np.abs(qmin))
        proxy = np.bincount(gbus, weights=proxy, minlength=net.n_bus)[gbus]
        qmin = np.where(np.isinf(qmin), np.sign(qmin) * proxy, qmin)
        qmax = np.where(np.isinf(qmax), np.sign(qmax) * proxy, qmax)
        tot = np.bincount(gbus, weights=q_each, minlength=net.n_bus)
        qmin_b = np.bincount(gbus, weights=qmin, minlength=net.n_bus)
        qmax_b = np.bincount(gbus, weights=qmax, minlength=net.n_bus)
        eps = np.finfo(float).eps
        rng = qmax_b - qmin_b
        split = qmin + ((tot - qmin_b) / (rng + eps))[gbus] * (qmax - qmin)
        flat = np.abs(rng[gbus]) < 10 * eps
        split[flat] = (qmin + (tot - qmin_b)[gbus] / count)[flat]
        q_each = split
    qg_out[sel] = q_each
    for ref in bt.ref:
        at = sel[gbus == ref]
        if at.size:
            pg_out[at[0]] = sinj.real[ref] + pd[ref] - pg_out[at[1:]].sum()
    return pg_out, qg_out


# One ACPowerFlow per live Network (weak keys: a network's copy or pickle starts without one,
# and the cache never keeps a network alive), stored with a fingerprint of every Network array
# the solver's admittances and Newton layouts are built from, and a lock (the solver's LU
# buffers are shared state).
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _fingerprint(net: Network) -> bytes:
    """Bytes of the Network arrays an :class:`ACPowerFlow` depends on: an edit of any of them
    (``net.x0[k] = ...``, a bus type) changes the fingerprint and so rebuilds the solver."""
    arrays = (net.f, net.t, net.gen_bus, net.types, net.r, net.x0, net.b_charging, net.tap,
              net.ysh)
    return b"".join(np.ascontiguousarray(a).tobytes() for a in arrays) \
        + np.array([net.n_bus, net.n_branch, net.n_gen]).tobytes()


def cached_power_flow(net: Network) -> tuple[ACPowerFlow, threading.Lock]:
    """The :class:`ACPowerFlow` kept for ``net`` and the lock to hold while solving with it.

    Its Newton layouts, fixed-pattern LU orderings and admittances are built once per network,
    so a repeated :func:`run_ac_pf` costs the solve (case118: ~2.8 ms -> ~0.3 ms). It is rebuilt
    whenever an array it was built from has changed since (the cache is keyed on their bytes).
    """
    key = _fingerprint(net)
    entry = _CACHE.get(net)
    if entry is None or entry[0] != key:
        entry = (key, ACPowerFlow(net), threading.Lock())
        _CACHE[net] = entry
    return entry[1], entry[2]


def run_ac_pf(case: Case | Network, *, enforce_q_limits: bool = False, tol: float = 1e-8,
              max_iter: int = 10, compiled: bool = True) -> PowerFlowResult:
    """MATPOWER-style ``runpf`` on a case: its set-points, its voltages as the start.

    Given a :class:`~gridopt.network.Network`, the solver is cached for it
    (:func:`cached_power_flow`, rebuilt if the network's arrays were edited); given a
    :class:`Case`, a new network is built each call (a case's arrays may be edited between
    calls, and a Network is a snapshot of its case's topology and branch data).
    ``compiled=False`` is for a process that solves once: numpy's Newton loop, no numba
    loaded (see :class:`ACPowerFlow`), and nothing cached."""
    if not isinstance(case, Network) or not compiled:
        net = case if isinstance(case, Network) else Network(case)
        return ACPowerFlow(net, compiled=compiled).solve(enforce_q_limits=enforce_q_limits,
                                                         tol=tol, max_iter=max_iter)
    pf, lock = cached_power_flow(case)
    with lock:
        return pf.solve(enforce_q_limits=enforce_q_limits, tol=tol, max_iter=max_iter)


@dataclass
class DCPowerFlowResult:
    """DC power flow: angles (degrees), branch flows and injections in MW."""

    bus: np.ndarray
    va_deg: np.ndarray
    pf: np.ndarray          # MW per case branch row
    pg: np.ndarray          # MW per case gen row (the reference generator balances)


def run_dc_pf(case: Case | Network, *, x: np.ndarray | None = None,
              pg: np.ndarray | None = None, pd: np.ndarray | None = None) -> DCPowerFlowResult:
    """DC power flow ``Bbus theta = P`` with the reference angles fixed (MATPOWER's ``dcpf``).

    ``pg`` (p.u., in-service generators) and ``pd`` (p.u., per bus) default to the case's.
    As in MATPOWER, every reference bus keeps its angle (a case may have several, e.g. one per
    island) and its first generator takes that bus's imbalance, so the power balance holds at
    every bus. Raises :class:`~gridopt.errors.NetworkError` for an island without a reference
    bus (the system is singular: MATPOWER's ``dcpf`` fails there too) and for a solution that
    is not finite (data so extreme that the solve overflows).
    """
    net = case if isinstance(case, Network) else Network(case)
    bt = net.bus_types
    orphans = net.unreferenced_islands()
    if orphans:
        buses = net.case.bus_numbers[orphans[0]]
        shown = ", ".join(str(b) for b in buses[:10]) + (", ..." if buses.size > 10 else "")
        raise NetworkError(f"{len(orphans)} island(s) without a reference bus, e.g. bus(es) "
                           f"{shown}: the DC power flow has no unique solution (give each "
                           "island a reference bus with a generator, or mark its buses "
                           "isolated, BUS_TYPE = 4)")
    bbus, bf, pbusinj, pfinj = net.dc_matrices(x)
    pg0, _, _ = net.gen_setpoints()
    pd0, _ = net.loads()
    pg = pg0.copy() if pg is None else np.asarray(pg, float).copy()
    pd = pd0 if pd is None else np.asarray(pd, float)
    if pg.shape != pg0.shape or pd.shape != pd0.shape:
        raise NetworkError(f"pg needs {pg0.size} entries (in-service generators) and pd "
                           f"{pd0.size} (buses); got {pg.size} and {pd.size}")
    if not (np.all(np.isfinite(pg)) and np.all(np.isfinite(pd))):
        raise NetworkError("pg or pd contains NaN or Inf")
    gs = net.case.bus[:, idx.GS] / net.base_mva
    ref = bt.ref
    with np.errstate(all="ignore"):
        pbus = net.Cg @ pg - pd - gs - pbusinj
        va = np.deg2rad(net.case.bus[:, idx.VA]).copy()
        live = np.r_[bt.pv, bt.pq]
        if live.size:
            b_live = bbus[live]
            rhs = pbus[live] - b_live[:, ref] @ va[ref]
            va[live] = spla.spsolve(b_live[:, live].tocsc(), rhs)
        flows = bf @ va + pfinj
        # every reference bus's first generator takes its bus's imbalance (MATPOWER's runpf)
        p_ref = bbus[ref] @ va + pbusinj[ref] + pd[ref] + gs[ref]
        for k, r in enumerate(ref):
            at_ref = np.flatnonzero(net.gen_bus == r)
            if at_ref.size:
                pg[at_ref[0]] = p_ref[k] - pg[at_ref[1:]].sum()
        va_deg = np.rad2deg(va)
        pf_all = np.zeros(net.case.n_branch)
        pf_all[net.branch_rows] = flows * net.base_mva
        pg_all = np.zeros(net.case.n_gen)
        pg_all[net.gen_rows] = pg * net.base_mva
    if not (np.isfinite(va_deg).all() and np.isfinite(pf_all).all()
            and np.isfinite(pg_all).all()):
        raise NetworkError("the DC power flow has no finite solution: the data overflow "
                           "(extreme impedances, taps, loads or angles) or the system is "
                           "singular")
    return DCPowerFlowResult(bus=net.case.bus_numbers, va_deg=va_deg, pf=pf_all, pg=pg_all)
