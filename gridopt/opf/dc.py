"""DC OPF (B-theta) with MTD set-points as DPP parameters.

Network model (MATPOWER's DC OPF): ``Bbus theta + Pbusinj = P_inj`` at every bus, with shunt
conductances drawn at 1 p.u.; branch flows ``b_l (theta_f - theta_t - shift_l)`` limited by
``rateA`` (soft: a penalised slack, reported; 0, Inf or >= 1e10 MVA is no limit, as in
MATPOWER); angle-difference limits where the case sets them (MATPOWER: 0, -360/+360 or beyond,
and -Inf/+Inf, are no limit; ANGMIN = +Inf or ANGMAX = -Inf cannot be read); every reference
angle fixed at its case value (MATPOWER's ``opf_setup``: all REF buses, e.g. one per island).
The susceptances of D-FACTS lines are parameters, so a new ``dx`` is a re-solve, not a
rebuild; all other lines' terms are constant matrices.
"""

from __future__ import annotations

import functools

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from gridopt import idx
from gridopt.opf.base import TIE_BREAK, OPFModel
from gridopt.opf.compiled import SolveOutcome
from gridopt.opf.result import OPFResult
from gridopt.sparse_util import matvec


class DCOPF(OPFModel):
    """DC OPF compiled once; :meth:`solve` re-solves with new set-points.

    Default solver: OSQP when the cost is strictly convex in every dispatchable generator
    (all quadratic), else Clarabel. ADMM converges slowly on the LP part that linear or
    piecewise-linear costs create (measured: MATPOWER's case30pwl does not reach 1e-4 in
    200,000 OSQP iterations; Clarabel solves it in 14), while on quadratic costs OSQP with
    polishing is exact and the fastest re-solve.
    """

    formulation = "dc"

    def _diagnose_network(self) -> str:
        """The DC model has no voltage magnitudes: only its angle-difference limits remain."""
        return "network constraints (angle-difference limits)"

    @property
    def default_solver(self) -> str:  # type: ignore[override]
        c = self.costs
        dispatchable = self.pmax > self.pmin
        strictly_convex = not c.pwl_gens and bool(np.all(c.c2[dispatchable] > 0))
        return "OSQP" if strictly_convex else "CLARABEL"

    def _network(self) -> tuple[list[cp.Constraint], cp.Expression]:
        net, nb = self.net, self.net.n_bus
        b0 = net.dc_susceptance()
        A = (net.Cf - net.Ct).tocsr()                  # branch-bus incidence
        dpos = self.dfacts_pos
        fixed = np.setdiff1d(np.arange(net.n_branch), dpos)
        self.theta = cp.Variable(nb, name="theta")
        th = self.theta
        A_fix = A[fixed]
        Bf_fix = sp.diags(b0[fixed]) @ A_fix
        pfinj_fix = -b0[fixed] * net.shift_rad[fixed]
        inj_net = (A_fix.T @ Bf_fix) @ th + A_fix.T @ pfinj_fix
        self.p_bd = cp.Parameter(dpos.size, name="dfacts_susceptance", value=b0[dpos])
        flows_d = None
        if dpos.size:
            A_d = A[dpos]
            flows_d = cp.multiply(self.p_bd, A_d @ th - net.shift_rad[dpos])
            inj_net = inj_net + A_d.T @ flows_d
        gs = net.case.bus[:, idx.GS] / self.base
        live = np.flatnonzero(self.live)             # isolated buses carry no balance
        refs = net.bus_types.ref
        cons = [(self.p_injection - gs - inj_net)[live] == 0,
                th[refs] == np.deg2rad(net.case.bus[refs, idx.VA])]
        # soft line limits
        rate = net.rate_a
        penalty = 0.0
        self._limited = {}
        for group, lines, flow in (("fixed", fixed, None), ("dfacts", dpos, flows_d)):
            lim = np.flatnonzero(rate[lines] > 0)
            if lim.size == 0:
                continue
            if group == "fixed":
                f = Bf_fix[lim] @ th + pfinj_fix[lim]
            else:
                f = flow[lim]
            s = cp.Variable(lim.size, name=f"line_slack_{group}")
            r = rate[lines][lim]
            cons += [f <= r + s, -f <= r + s, s >= 0]
            w = self.line_penalty * self.base
            penalty = penalty + w * cp.sum(s) + TIE_BREAK * w * cp.sum_squares(s)
            self._limited[group] = (lines[lim], s)
        # angle-difference limits, only where the case sets them (MATPOWER: 0 means none)
        full = np.deg2rad(360.0)
        # (the case's validation leaves only limits below +360 / above -360 degrees, and -Inf
        # / +Inf, which the comparisons below treat as none)
        angmin = np.where(net.angmin == 0, -full, net.angmin)
        angmax = np.where(net.angmax == 0, full, net.angmax)
        ang = np.flatnonzero((angmin > -full) | (angmax < full))
        if ang.size:
            d = A[ang] @ th
            lo, hi = angmin[ang], angmax[ang]
            has_lo, has_hi = lo > -full, hi < full
            if has_lo.any():
                cons.append(d[np.flatnonzero(has_lo)] >= lo[has_lo])
            if has_hi.any():
                cons.append(d[np.flatnonzero(has_hi)] <= hi[has_hi])
        self._A, self._b0 = A, b0
        return cons, penalty

    @functools.cached_property
    def _dfacts_tap(self) -> np.ndarray:
        return self.net.tap_ratio[self.dfacts_pos]

    def _check_network_data(self) -> None:
        net = self.net
        b0 = net.dc_susceptance()
        rows = net.branch_rows
        self._require(b0, net.x0, "branch", rows, "BR_X", "p.u. (a DC susceptance 1 / (x tap))")
        self._require(b0 * net.shift_rad, net.case.branch[rows, idx.SHIFT], "branch", rows,
                      "SHIFT", "degrees (its injection b shift)")

    def _set_network_parameters(self, x: np.ndarray) -> None:
        """The D-FACTS lines' susceptances ``1 / (x tap)``, computed on those lines only (the
        other lines' reactances are the case's, checked when the OPF was built); a zero
        reactance raises through :meth:`Network.dc_susceptance`, as before."""
        dpos = self.dfacts_pos
        if dpos.size:
            xd = x[dpos]
            if (xd == 0).any():
                self.net.dc_susceptance(x)
            self._set(self.p_bd, 1.0 / (xd * self._dfacts_tap))

    def _network_result(self, out: SolveOutcome, res: OPFResult) -> None:
        net, base = self.net, self.base
        th = out.values[self.theta.id]
        b = 1.0 / (res.reactance * net.tap_ratio)     # dc_susceptance: x checked already
        flows = b * (matvec(self._A, th) - net.shift_rad)
        res.flow_mw[net.branch_rows] = flows * base
        for lines, s in self._limited.values():
            slack = np.maximum(out.values[s.id], 0.0) * base
            slack[slack < 1e-7] = 0.0
            res.line_slack_mw[net.branch_rows[lines]] = slack
        res.va_deg = np.rad2deg(th)
