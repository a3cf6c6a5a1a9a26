"""SOCP relaxation of the AC OPF in W-space (Jabr), as PowerModels' ``SOCWRPowerModel``.

Variables: ``w_i = |V_i|^2`` per bus and ``wr + j wi = V_f conj(V_t)`` per bus pair (parallel
branches share one pair, as in PowerModels), generator P and Q, branch P/Q at both ends.
Constraints: Ohm's law of the pi model linear in ``(w_f, w_t, wr, wi)`` (taps and phase
shifters included), bus balance with shunts ``Gs w`` and ``Bs w``, the rotated cone
``wr^2 + wi^2 <= w_f w_t`` per pair, voltage bounds on ``w``, thermal limits
``p^2 + q^2 <= rateA^2`` at both ends (soft), and angle-difference limits as
``tan(angmin) wr <= wi <= tan(angmax) wr`` where the case sets limits within +-90 degrees.
D-FACTS lines' series conductance and susceptance are parameters, so a new ``dx`` re-solves.

It is a relaxation: its optimum is a lower bound on the AC OPF optimum. The voltages
reported are ``sqrt(w)``; angles are recovered along a spanning tree from ``atan2(wi, wr)``.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order

from gridopt import idx
from gridopt.opf.base import TIE_BREAK, OPFModel, _selector, bound
from gridopt.opf.compiled import SolveOutcome
from gridopt.opf.result import OPFResult


class SOCPOPF(OPFModel):
    """SOCWR OPF compiled once; :meth:`solve` re-solves with new set-points (Clarabel)."""

    formulation = "socp"
    default_solver = "CLARABEL"

    def _build(self) -> None:
        net = self.net
        gen = net.case.gen[net.gen_rows]
        self.qmax, self.qmin = gen[:, idx.QMAX] / self.base, gen[:, idx.QMIN] / self.base
        self.v_qg = cp.Variable(net.n_gen, name="qg")
        super()._build()

    def _network(self) -> tuple[list[cp.Constraint], cp.Expression]:
        net, nb, nl = self.net, self.net.n_bus, self.net.n_branch
        bus = net.case.bus
        f, t = net.f, net.t
        # ---- bus pairs (parallel branches share one): orientation of the first branch
        lo, hi = np.minimum(f, t), np.maximum(f, t)
        keys, first, pair_of = np.unique(lo * nb + hi, return_index=True, return_inverse=True)
        pf_bus, pt_bus = f[first], t[first]
        npair = keys.size
        sign = np.where(f == pf_bus[pair_of], 1.0, -1.0)        # branch against pair direction
        self.pair_from, self.pair_to = pf_bus, pt_bus
        w = cp.Variable(nb, name="w")
        wr = cp.Variable(npair, name="wr")
        wi = cp.Variable(npair, name="wi")
        self.w, self.wr, self.wi = w, wr, wi
        vmax, vmin = self.vmax, self.vmin         # the case's VMIN/VMAX, or the v_band
        # VMAX = Inf is no upper limit (bound() leaves it out)
        cons = bound(w, vmin ** 2, vmax ** 2) + [
                cp.SOC(w[pf_bus] + w[pt_bus],
                       cp.vstack([2 * wr, 2 * wi, w[pf_bus] - w[pt_bus]]), axis=0)]
        # (bounds on wr, wi as PowerModels sets them are implied by the cone and w's bounds)
        # ---- Ohm's law per branch (PowerModels' constraint_ohms_yt_from/to in W-space).
        # Every coefficient is affine in the series admittance g + jb of its branch; lines
        # without D-FACTS get one constant sparse matrix, D-FACTS lines parameter products.
        tr, ti = net.tap.real, net.tap.imag
        tm2 = np.abs(net.tap) ** 2
        half_bc = net.b_charging / 2
        zero, one = np.zeros(nl), np.ones(nl)
        coef = {                    # name: (factor of g, factor of b, constant)
            "pf_w": (1 / tm2, zero, zero), "pf_r": (-tr / tm2, ti / tm2, zero),
            "pf_i": (-ti / tm2, -tr / tm2, zero), "qf_w": (zero, -1 / tm2, -half_bc / tm2),
            "pt_w": (one, zero, zero), "pt_r": (-tr / tm2, -ti / tm2, zero),
            "pt_i": (-ti / tm2, tr / tm2, zero), "qt_w": (zero, -one, -half_bc),
        }
        # flow = sum of (coefficient name, sign, state block): w_f / w_t / wr / wi (pair-oriented)
        terms = {
            "p_fr": (("pf_w", 1, "wf"), ("pf_r", 1, "wr"), ("pf_i", 1, "wi")),
            "q_fr": (("qf_w", 1, "wf"), ("pf_i", -1, "wr"), ("pf_r", 1, "wi")),
            "p_to": (("pt_w", 1, "wt"), ("pt_r", 1, "wr"), ("pt_i", 1, "wi")),
            "q_to": (("qt_w", 1, "wt"), ("pt_i", 1, "wr"), ("pt_r", -1, "wi")),
        }
        z2 = net.r ** 2 + net.x0 ** 2
        g0, b0 = net.r / z2, -net.x0 / z2
        dpos = self.dfacts_pos
        fixed = np.setdiff1d(np.arange(nl), dpos)
        # D-FACTS lines: one parameter per coefficient (set on the host from g, b), so each
        # Ohm term is a plain parameter x affine product (a smaller DPP tree to compile)
        self._coef = {k: tuple(a[dpos] for a in v) for k, v in coef.items()}
        self.p_coef = {k: cp.Parameter(dpos.size, name=f"dfacts_{k}",
                                       value=ag * g0[dpos] + ab * b0[dpos] + a0)
                       for k, (ag, ab, a0) in self._coef.items()}
        nz = nb + 2 * npair
        col = {"wf": f, "wt": t, "wr": nb + pair_of, "wi": nb + npair + pair_of}
        scale = {"wf": one, "wt": one, "wr": one, "wi": sign}
        state = cp.hstack([w, wr, wi])
        flows_fixed, flows_d = {}, {}
        rows = np.arange(fixed.size)
        pd_ = pair_of[dpos]
        picks = {"wf": w[f[dpos]], "wt": w[t[dpos]], "wr": wr[pd_],
                 "wi": cp.multiply(sign[dpos], wi[pd_])} if dpos.size else {}
        for name, parts in terms.items():
            data, cols = [], []
            for cname, sgn, blk in parts:
                ag, ab, a0 = coef[cname]
                val = (ag * g0 + ab * b0 + a0) * sgn * scale[blk]
                data.append(val[fixed])
                cols.append(col[blk][fixed])
            K = sp.csr_matrix((np.concatenate(data), (np.tile(rows, 3), np.concatenate(cols))),
                              shape=(fixed.size, nz))
            flows_fixed[name] = K
            if dpos.size:
                expr = 0
                for cname, sgn, blk in parts:
                    expr = expr + cp.multiply(self.p_coef[cname], sgn * picks[blk])
                flows_d[name] = expr
        self._pair_of, self._sign = pair_of, sign
        # ---- bus balance (shunts at the bus voltage squared)
        gs, bs = bus[:, idx.GS] / self.base, bus[:, idx.BS] / self.base
        Cf_T, Ct_T = net.Cf.T.tocsr(), net.Ct.T.tocsr()
        BP = Cf_T[:, fixed] @ flows_fixed["p_fr"] + Ct_T[:, fixed] @ flows_fixed["p_to"]
        BQ = Cf_T[:, fixed] @ flows_fixed["q_fr"] + Ct_T[:, fixed] @ flows_fixed["q_to"]
        p_net = BP @ state
        q_net = BQ @ state
        if dpos.size:
            p_net = p_net + Cf_T[:, dpos] @ flows_d["p_fr"] + Ct_T[:, dpos] @ flows_d["p_to"]
            q_net = q_net + Cf_T[:, dpos] @ flows_d["q_fr"] + Ct_T[:, dpos] @ flows_d["q_to"]
        q_inj = net.Cg @ self.v_qg - self.p_qd
        if self.load_bus.size:
            q_inj = q_inj + _selector(self.load_bus, nb) @ cp.multiply(
                self.p_shed_q, self.v_shed)
        live = np.flatnonzero(self.live)             # isolated buses carry no balance
        cons += [(self.p_injection - cp.multiply(gs, w) - p_net)[live] == 0,
                 (q_inj + cp.multiply(bs, w) - q_net)[live] == 0]
        # ---- generator reactive limits (upstream generators scale with availability)
        local = np.setdiff1d(np.arange(net.n_gen), self.upstream)
        if local.size:
            cons += bound(self.v_qg[local], self.qmin[local], self.qmax[local])
        if self.upstream.size:
            up = self.upstream
            cons += bound(self.v_qg[up], self.qmin[up], self.qmax[up], self.p_upstream)
        # ---- thermal limits, soft: ||(p, q)|| <= rateA + s at both ends
        penalty = 0.0
        lim = np.flatnonzero(net.rate_a > 0)
        self._limited = lim
        if lim.size:
            self.v_line_slack = cp.Variable(lim.size, name="line_slack")
            s = self.v_line_slack
            pos = np.full(nl, -1)
            pos[lim] = np.arange(lim.size)
            cons.append(s >= 0)
            for group, lines in (("fixed", fixed), ("dfacts", dpos)):
                k = np.flatnonzero(net.rate_a[lines] > 0)
                if k.size == 0:
                    continue
                r = net.rate_a[lines][k] + s[pos[lines[k]]]
                if group == "fixed":
                    ends = [(flows_fixed["p_fr"][k] @ state, flows_fixed["q_fr"][k] @ state),
                            (flows_fixed["p_to"][k] @ state, flows_fixed["q_to"][k] @ state)]
                else:
                    ends = [(flows_d["p_fr"][k], flows_d["q_fr"][k]),
                            (flows_d["p_to"][k], flows_d["q_to"][k])]
                cons += [cp.SOC(r, cp.vstack([p, q]), axis=0) for p, q in ends]
            wpen = self.line_penalty * self.base
            penalty = wpen * cp.sum(s) + TIE_BREAK * wpen * cp.sum_squares(s)
        # ---- angle-difference limits where the case sets them within +-90 degrees
        half = np.pi / 2
        amin = np.full(npair, -half)
        amax = np.full(npair, half)
        # MATPOWER: a limit of 0 means no limit
        lo_b = np.where(net.angmin == 0, -half, net.angmin)
        hi_b = np.where(net.angmax == 0, half, net.angmax)
        np.maximum.at(amin, pair_of, np.where(sign > 0, lo_b, -hi_b))
        np.minimum.at(amax, pair_of, np.where(sign > 0, hi_b, -lo_b))
        has_lo, has_hi = amin > -half + 1e-9, amax < half - 1e-9
        if has_lo.any():
            k = np.flatnonzero(has_lo)
            cons.append(wi[k] >= cp.multiply(np.tan(amin[k]), wr[k]))
        if has_hi.any():
            k = np.flatnonzero(has_hi)
            cons.append(wi[k] <= cp.multiply(np.tan(amax[k]), wr[k]))
        return cons, penalty

    def _check_network_data(self) -> None:
        net = self.net
        y = np.abs(np.vstack(net.branch_admittances())).max(axis=0)
        self._require(y, net.x0, "branch", net.branch_rows, "BR_X",
                      "p.u. (its admittance, with r, b and the tap)")

    def _set_network_parameters(self, x: np.ndarray) -> None:
        if self.dfacts_pos.size:
            d = self.dfacts_pos
            z2 = self.net.r[d] ** 2 + x[d] ** 2
            g, b = self.net.r[d] / z2, -x[d] / z2
            for k, (ag, ab, a0) in self._coef.items():
                self._set(self.p_coef[k], ag * g + ab * b + a0)

    def _network_result(self, out: SolveOutcome, res: OPFResult) -> None:
        net, base, val = self.net, self.base, out.values
        qg_all = np.zeros(net.case.n_gen)
        qg_all[net.gen_rows] = val[self.v_qg.id] * base
        res.qg = qg_all
        w = np.maximum(val[self.w.id], 0.0)
        res.vm = np.sqrt(w)
        wr, wi = val[self.wr.id][self._pair_of], self._sign * val[self.wi.id][self._pair_of]
        yff, yft, _, _ = net.branch_admittances(res.reactance)
        s_from = np.conj(yff) * w[net.f] + np.conj(yft) * (wr + 1j * wi)
        res.flow_mw[net.branch_rows] = s_from.real * base
        if self._limited.size:
            slack = np.maximum(val[self.v_line_slack.id], 0.0) * base
            slack[slack < 1e-7] = 0.0
            res.line_slack_mw[net.branch_rows[self._limited]] = slack
        res.va_deg = np.rad2deg(self._angles(val[self.wr.id], val[self.wi.id]))

    def _angles(self, wr: np.ndarray, wi: np.ndarray) -> np.ndarray:
        """Bus angles along a BFS tree from the reference: theta_t = theta_f - atan2(wi, wr)."""
        nb = self.net.n_bus
        f, t = self.pair_from, self.pair_to
        d = np.arctan2(wi, wr)
        # adjacency with +d on f->t, -d on t->f; keep the pair index to read it back
        G = sp.csr_matrix((np.r_[np.arange(f.size), np.arange(f.size)] + 1,
                           (np.r_[f, t], np.r_[t, f])), shape=(nb, nb))
        va0 = np.deg2rad(self.net.case.bus[:, idx.VA])
        theta = np.full(nb, np.nan)
        # from every reference bus (one per island, as MATPOWER allows), then from any bus
        # still unreached (an island without a reference, an isolated bus: its case angle)
        starts = list(self.net.bus_types.ref)
        while starts:
            start = int(starts.pop(0))
            if not np.isnan(theta[start]):
                continue
            order, pred = breadth_first_order(G, start, directed=False,
                                              return_predecessors=True)
            theta[start] = va0[start]
            for node in order[1:]:
                p = pred[node]
                k = int(G[p, node]) - 1
                theta[node] = theta[p] - d[k] if f[k] == p else theta[p] + d[k]
            if not starts:
                starts = list(np.flatnonzero(np.isnan(theta))[:1])
        return theta
