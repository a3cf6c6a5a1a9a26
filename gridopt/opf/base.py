"""What the DC and SOCP OPFs share: devices, parameters, costs, soft constraints, results.

An OPF is built once for a network and a fixed set of devices — D-FACTS lines, BES units, a
boundary bus, the upstream-grid generators — and compiled once (:class:`CompiledProblem`). The
moving-target-defence set-points and the operating point are cvxpy **parameters**, set anew for
every :meth:`OPFModel.solve`:

==================  ============================================================
``dx``              D-FACTS reactance changes, fraction of x0 (``x = x0 (1 + dx)``)
``pd_mw, qd_mvar``  bus loads
``bes_mw``          BES set-points, + discharging / - charging
``soc_mwh``         BES state of charge at the start of the step
``export_mw``       net export at the boundary bus (a load there; negative = import)
``islanded``        upstream grid unavailable: no import at the slack bus
==================  ============================================================

Soft constraints keep every solve feasible where physics allows, with prices in this order:
line-limit slack (VOLL / 4: an overload is reported by the AC check and penalised in the
agent's reward, but it is better than cutting customers), BES set-point deviation (VOLL / 2:
the agent's set-point is honoured unless the battery's own energy limits or a supply deficit
forbid it, never for economics) and load shedding per load bus (a fraction ``sigma`` in [0, 1]
of its load at VOLL, so shedding covers exactly a supply deficit). VOLL defaults to
max(1000 $/MWh, 10 x the largest marginal cost).

Each penalty carries a small quadratic term as well: at zero it changes nothing, but it makes
the problem strongly convex in those variables, which is what lets OSQP converge in ~100
iterations and polish to an exact active set (without it OSQP needs thousands of iterations on
the LP-like penalty block and polishing fails). A side effect, documented: when shedding is
needed it is spread over buses rather than piled on one.

Data ranges: every number the problem is built from (loads, shunts, cost coefficients in the
solver's units, susceptances, phase-shift injections) must lie within ``+-OPF_DATA_LIMIT``
(1e12, per unit and $/h); otherwise the build raises :class:`~gridopt.errors.CaseDataError`
naming the row and field. Limits at or beyond it count as no limit on their permissive side
(``PMAX = 1e308`` MW, like ``Inf``) and are clipped to it on the other (``PMIN = 1e308`` MW
stays impossible). A generator with ``PMIN > PMAX`` makes every solve in which it is available
raise :class:`~gridopt.errors.OPFInfeasibleError` (family "generator limits", naming it).
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Mapping, Sequence

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from gridopt import idx
from gridopt.cases.case import Case
from gridopt.devices import BESUnit, DFactsLine
from gridopt.errors import (
    GridoptError,
    NetworkError,
    OPFError,
    OPFInfeasibleError,
    OPFSolverError,
)
from gridopt.network import Network
from gridopt.opf.compiled import CompiledProblem, SolveOutcome
from gridopt.opf.result import BESDispatch, OPFResult
from gridopt.powerflow import ACPowerFlow

OK_STATUSES = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
# quadratic tie-breaker of every soft constraint, relative to its linear price per p.u.:
# enough strong convexity for OSQP, small enough that the price order holds for large slacks
TIE_BREAK = 0.3
# the largest magnitude of the problem's data, per unit and $/h (module docstring)
OPF_DATA_LIMIT = 1e12


def bound(expr: cp.Expression, lo: np.ndarray, hi: np.ndarray,
          scale: cp.Expression | None = None) -> list[cp.Constraint]:
    """``lo <= expr <= hi``; a bound at or beyond ``OPF_DATA_LIMIT`` on its permissive side
    (MATPOWER's Inf: no limit) is left out, one on the wrong side (an upper bound of -Inf) is
    clipped to ``-+OPF_DATA_LIMIT`` (still impossible, in numbers a solver can hold);
    ``scale`` multiplies both bounds (availability of the upstream grid)."""
    out = []
    for b, upper in ((np.asarray(lo, float), False), (np.asarray(hi, float), True)):
        k = np.flatnonzero(~(b >= OPF_DATA_LIMIT) if upper else ~(b <= -OPF_DATA_LIMIT))
        if k.size == 0:
            continue
        rhs = np.clip(b[k], -OPF_DATA_LIMIT, OPF_DATA_LIMIT)
        rhs = rhs if scale is None else scale * rhs
        out.append(expr[k] <= rhs if upper else expr[k] >= rhs)
    return out


def _selector(rows: np.ndarray, n_rows: int) -> sp.csr_matrix:
    """``n_rows x len(rows)`` 0/1 matrix placing column k at row ``rows[k]``."""
    return sp.csr_matrix((np.ones(len(rows)), (np.asarray(rows, np.int64), np.arange(len(rows)))),
                         shape=(n_rows, len(rows)))


class GenCosts:
    """In-service generators' costs split into quadratic polynomials and convex piecewise-linear.

    Polynomial costs of degree > 2 are rejected (not representable in a QP/SOCP); a
    non-convex piecewise-linear cost is rejected too (its epigraph would be wrong).
    """

    def __init__(self, net: Network) -> None:
        case = net.case
        if case.gencost is None:
            raise OPFError("the case has no mpc.gencost: an OPF needs generator costs")
        if case.gencost.shape[0] == 2 * case.n_gen:
            warnings.warn("reactive-power cost rows of mpc.gencost are ignored", stacklevel=3)
        rows = case.gencost[net.gen_rows]
        ng = net.n_gen
        self.c2, self.c1, self.c0 = np.zeros(ng), np.zeros(ng), np.zeros(ng)
        self.pwl_gens: list[int] = []
        self.pwl_slopes: list[np.ndarray] = []
        self.pwl_intercepts: list[np.ndarray] = []
        for k, row in enumerate(rows):
            model, n = int(row[idx.MODEL]), int(row[idx.NCOST])
            case_row = int(net.gen_rows[k])
            if model == idx.POLYNOMIAL:
                coeffs = row[idx.COST:idx.COST + n][::-1]          # c0, c1, c2, ...
                if n > 3 and np.any(coeffs[3:] != 0):
                    raise OPFError(f"gencost row {case_row + 1}: polynomial of degree {n - 1} "
                                   "cannot be expressed in a QP/SOCP OPF (degree <= 2 only)")
                padded = np.zeros(3)
                padded[:min(n, 3)] = coeffs[:3]
                if padded[2] < 0:
                    raise OPFError(f"gencost row {case_row + 1}: negative quadratic coefficient "
                                   "makes the cost non-convex")
                self.c0[k], self.c1[k], self.c2[k] = padded
            else:
                pts = row[idx.COST:idx.COST + 2 * n].reshape(n, 2)
                x, y = pts[:, 0], pts[:, 1]
                m = np.diff(y) / np.diff(x)
                if np.any(np.diff(m) < -1e-9 * np.maximum(1.0, np.abs(m[:-1]))):
                    raise OPFError(f"gencost row {case_row + 1}: piecewise-linear cost is not "
                                   "convex (slopes must not decrease)")
                self.pwl_gens.append(k)
                self.pwl_slopes.append(m)
                self.pwl_intercepts.append(y[:-1] - m * x[:-1])

    def marginal_cost_max(self, pmax_mw: np.ndarray, unlimited_mw: float = np.inf) -> float:
        """Largest marginal cost ($/MWh) any generator reaches within its limits; an infinite
        ``PMAX`` counts as ``unlimited_mw``."""
        pmax = np.where(np.isinf(pmax_mw), unlimited_mw, pmax_mw)
        mc = 2 * self.c2 * np.maximum(pmax, 0) + self.c1
        for m in self.pwl_slopes:
            mc = np.r_[mc, m]
        return float(np.max(np.abs(mc))) if mc.size else 0.0

    def value(self, pg_mw: np.ndarray) -> float:
        """Cost in $/h of dispatch ``pg_mw`` (in-service order)."""
        total = float((self.c2 * pg_mw ** 2 + self.c1 * pg_mw + self.c0).sum())
        for k, m, c in zip(self.pwl_gens, self.pwl_slopes, self.pwl_intercepts):
            total += float(np.max(m * pg_mw[k] + c))
        return total


class OPFModel:
    """Common machinery; :class:`~gridopt.opf.dc.DCOPF` and :class:`~gridopt.opf.socp.SOCPOPF`
    add the network constraints of their formulation in :meth:`_network`."""

    formulation = "base"
    default_solver = "OSQP"

    def __init__(self, case: Case | Network, *, dfacts: Sequence[DFactsLine | int] = (),
                 bes: Sequence[BESUnit] = (), boundary_bus: int | None = None,
                 upstream_gens: Sequence[int] | str | None = "ref", dt_h: float = 0.5,
                 voll: float | None = None, solver: str | None = None,
                 solver_settings: Mapping | None = None,
                 v_band: tuple[float, float] | None = None,
                 memory_limit_gib: float | None = None) -> None:
        """``v_band`` ``(lo, hi)`` p.u. is one voltage band for every bus (the SOCP's bounds on
        ``w`` and the AC check's limits); ``None`` (the default) takes each bus's ``VMIN`` and
        ``VMAX`` from the case, as MATPOWER's OPF does (``VMAX = Inf``: no upper limit).
        ``memory_limit_gib`` overrides the build-memory limit
        (:data:`gridopt.opf.compiled.MEMORY_LIMIT_GIB`, env ``GRIDOPT_OPF_MEMORY_GIB``): a
        build estimated above it raises :class:`~gridopt.errors.OPFTooLargeError`."""
        self.net = case if isinstance(case, Network) else Network(case)
        net = self.net
        self.case = net.case
        self.base = net.base_mva
        self.dt_h = float(dt_h)
        if not (np.isfinite(self.dt_h) and self.dt_h > 0):
            raise NetworkError(f"dt_h must be a positive number of hours, got {dt_h!r}")
        self.v_band = _checked_band(v_band)
        self.vmin, self.vmax = voltage_limits(self.case, self.v_band)
        self.dfacts = [d if isinstance(d, DFactsLine) else DFactsLine(int(d)) for d in dfacts]
        self.dfacts_pos = net.branch_positions([d.row - 1 for d in self.dfacts]) \
            if self.dfacts else np.zeros(0, np.int64)
        if len(set(self.dfacts_pos.tolist())) != len(self.dfacts_pos):
            raise NetworkError("a branch carries two D-FACTS devices")
        self.bes = list(bes)
        self.bes_bus = net.case.bus_index([u.bus for u in self.bes]) if self.bes else \
            np.zeros(0, np.int64)
        self.boundary_bus = boundary_bus
        self.boundary_index = int(net.case.bus_index(boundary_bus)[0]) \
            if boundary_bus is not None else None
        self.upstream = self._upstream(upstream_gens)
        self.costs = GenCosts(net)
        gen = net.case.gen[net.gen_rows]
        self.pmax, self.pmin = gen[:, idx.PMAX] / self.base, gen[:, idx.PMIN] / self.base
        pd0, qd0 = net.loads()
        self.pd0, self.qd0 = pd0, qd0
        # buses whose load can be shed: those drawing active power in the case (a negative
        # load is an injection, and shedding it must not earn the VOLL)
        self.live = net.types != idx.NONE          # isolated buses are out of the problem
        self.load_bus = np.flatnonzero((pd0 > 0) & self.live)
        self._check_data()
        # an unlimited Pmax (Inf, or beyond the data limit) counts as the whole load (at least
        # 1 p.u.) for the marginal cost that sets VOLL
        whole = max(float(np.sum(np.maximum(pd0[self.live], 0))), 1.0) * self.base
        pmax_mw = np.where(self.pmax >= OPF_DATA_LIMIT, np.inf, gen[:, idx.PMAX])
        mc = self.costs.marginal_cost_max(pmax_mw, whole)
        self.voll = float(voll) if voll is not None else max(1000.0, 10.0 * mc)   # $/MWh
        self.line_penalty = 0.25 * self.voll
        self.bes_deviation_penalty = 0.5 * self.voll
        self.solver = (solver or self.default_solver).upper()
        # generators whose PMIN exceeds PMAX: every solve in which one is available fails
        bad = np.flatnonzero(self.pmin > self.pmax)
        self._limit_conflicts = bad
        try:
            self._build()
        except GridoptError:
            raise
        except (ValueError, ArithmeticError) as exc:      # cvxpy's checks of the data
            raise OPFError(f"the {self.formulation.upper()} OPF cannot be built from this "
                           f"case: {type(exc).__name__}: {exc}") from exc
        self.compiled = CompiledProblem(self.problem, self.solver, solver_settings,
                                        memory_limit_gib=memory_limit_gib)
        self.acpf = ACPowerFlow(net)          # the AC check reuses its Jacobian layout
        self.out_of_service_rows = np.setdiff1d(np.arange(self.case.n_branch), net.branch_rows)
        # when islanded, the in-service local generator with the largest Pmax is the AC slack
        local = self.local_gens
        self.island_slack = int(local[np.argmax(self.pmax[local])]) if local.size else None

    # ------------------------------------------------------------------ building
    def _check_data(self) -> None:
        """Every number the problem is built from within +-OPF_DATA_LIMIT in the solver's
        units (per unit, $/h); raises :class:`CaseDataError` naming the row and field."""
        case, net = self.case, self.net
        base = np.float64(self.base)
        live = np.flatnonzero(self.live)
        for col, name, unit in ((idx.PD, "PD", "MW"), (idx.QD, "QD", "MVAr"),
                                (idx.GS, "GS", "MW at 1 p.u."), (idx.BS, "BS", "MVAr at 1 p.u.")):
            raw = case.bus[live, col]
            self._require(raw / base, raw, "bus", live, name, unit)
        c, rows = self.costs, net.gen_rows
        with np.errstate(over="ignore", invalid="ignore"):
            for coeff, scale, name, unit in ((c.c2, base ** 2, "COST", "$/MW^2h (quadratic)"),
                                             (c.c1, base, "COST", "$/MWh (linear)"),
                                             (c.c0, 1.0, "COST", "$/h (constant)")):
                self._require(coeff * scale, coeff, "gencost", rows, name, unit)
            for k, m, b in zip(c.pwl_gens, c.pwl_slopes, c.pwl_intercepts):
                slope = np.max(np.abs(m))
                icpt = np.max(np.abs(b))
                self._require(np.r_[slope * base, icpt], np.r_[slope, icpt], "gencost",
                              np.full(2, rows[k]), "COST", "$/MWh, $/h (piecewise linear)")
        self._require(net.rate_a, net.rate_a * base, "branch", net.branch_rows, "RATE_A", "MVA")
        self._check_network_data()

    def _check_network_data(self) -> None:
        """The formulation's own network data (susceptances, admittances)."""

    def _require(self, values: np.ndarray, raw: np.ndarray, matrix: str, rows: np.ndarray,
                 name: str, unit: str) -> None:
        """``|values| < OPF_DATA_LIMIT`` (solver units), else name the row's ``raw`` value."""
        bad = ~(np.abs(values) < OPF_DATA_LIMIT)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            self.case._fail(matrix, int(rows[k]), name,
                            f"{raw[k]:g} {unit} is {values[k]:g} in the OPF's units (per unit on "
                            f"baseMVA = {self.base:g}, $/h): beyond what its solvers can "
                            f"represent (|value| < {OPF_DATA_LIMIT:g})")

    def _upstream(self, spec: Sequence[int] | str | None) -> np.ndarray:
        """In-service generator positions that stand for the upstream-grid import."""
        net = self.net
        if spec is None:
            return np.zeros(0, np.int64)
        if isinstance(spec, str):
            if spec != "ref":
                raise ValueError("upstream_gens must be 'ref', None or a list of gen rows")
            return np.flatnonzero(np.isin(net.gen_bus, net.bus_types.ref))
        rows = np.asarray(list(spec), np.int64) - 1
        pos = np.full(net.case.n_gen, -1)
        pos[net.gen_rows] = np.arange(net.n_gen)
        if rows.size and (rows.min() < 0 or rows.max() >= net.case.n_gen or (pos[rows] < 0).any()):
            raise NetworkError(f"upstream generator rows {list(spec)} must be in-service gen "
                               "rows (1-based)")
        return pos[rows]

    def _build(self) -> None:
        net, nb, ng = self.net, self.net.n_bus, self.net.n_gen
        nbes = len(self.bes)
        # ---- parameters (per unit)
        self.p_pd = cp.Parameter(nb, name="pd", value=self.pd0)
        self.p_qd = cp.Parameter(nb, name="qd", value=self.qd0)
        self.p_export = cp.Parameter(name="export", value=0.0)
        self.p_upstream = cp.Parameter(name="upstream_available", nonneg=True, value=1.0)
        # BES set-point split into its charge and discharge parts (both >= 0): deviations are
        # priced on each, and running against the set-point's direction (discharging when told
        # to charge) at 2 / (eta_c eta_d) times the price, so charging and discharging at once
        # can never buy a smaller deviation through the efficiency losses
        self.p_ch_set = cp.Parameter(nbes, name="bes_charge_setpoint", value=np.zeros(nbes))
        self.p_dis_set = cp.Parameter(nbes, name="bes_discharge_setpoint", value=np.zeros(nbes))
        self.p_dev_w = cp.Parameter((4, nbes), name="bes_deviation_weight", nonneg=True,
                                    value=np.ones((4, nbes)))
        # the sheddable part of each load bus: max(Pd, 0) (shedding an injection earns nothing)
        self.p_shed_p = cp.Parameter(self.load_bus.size, name="sheddable_p",
                                     value=self.pd0[self.load_bus])
        self.p_shed_q = cp.Parameter(self.load_bus.size, name="sheddable_q",
                                     value=self.qd0[self.load_bus])
        e_mid = np.array([0.5 * (u.soc_min + u.soc_max) * u.e_mwh for u in self.bes]) / self.base
        self.p_soc = cp.Parameter(nbes, name="soc", value=e_mid)
        self._bes_setpoint = np.zeros(nbes)
        # ---- variables
        self.v_pg = cp.Variable(ng, name="pg")
        self.v_shed = cp.Variable(self.load_bus.size, name="shed_fraction")
        self.v_ch = cp.Variable(nbes, name="bes_charge")
        self.v_dis = cp.Variable(nbes, name="bes_discharge")
        self.v_dev = cp.Variable((4, nbes), name="bes_deviation")   # ch+, ch-, dis+, dis-
        cons: list[cp.Constraint] = []
        # ---- generator limits; the upstream generators scale with availability
        local = self.local_gens = np.setdiff1d(np.arange(ng), self.upstream)
        if local.size:
            cons += bound(self.v_pg[local], self.pmin[local], self.pmax[local])
        if self.upstream.size:
            up = self.upstream
            cons += bound(self.v_pg[up], self.pmin[up], self.pmax[up], self.p_upstream)
        # ---- load shedding fractions
        if self.load_bus.size:
            cons += [self.v_shed >= 0, self.v_shed <= 1]
        # ---- BES (eq:bes)
        if nbes:
            pmax = np.array([u.p_mw for u in self.bes]) / self.base
            eta_c = np.array([u.eta_c for u in self.bes])
            eta_d = np.array([u.eta_d for u in self.bes])
            emin = np.array([u.soc_min * u.e_mwh for u in self.bes]) / self.base
            emax = np.array([u.soc_max * u.e_mwh for u in self.bes]) / self.base
            self.bes_next = self.p_soc + self.dt_h * (cp.multiply(eta_c, self.v_ch)
                                                      - cp.multiply(1.0 / eta_d, self.v_dis))
            d = self.v_dev
            cons += [self.v_ch >= 0, self.v_ch <= pmax, self.v_dis >= 0, self.v_dis <= pmax,
                     self.bes_next >= emin, self.bes_next <= emax,
                     self.v_ch - self.p_ch_set == d[0] - d[1],
                     self.v_dis - self.p_dis_set == d[2] - d[3], d >= 0]
        # ---- bus-level active injection from devices, loads and export (no network terms)
        Cg = net.Cg
        inj = Cg @ self.v_pg - self.p_pd
        if self.load_bus.size:
            inj = inj + _selector(self.load_bus, nb) @ cp.multiply(self.p_shed_p, self.v_shed)
        if nbes:
            inj = inj + _selector(self.bes_bus, nb) @ (self.v_dis - self.v_ch)
        if self.boundary_index is not None:
            e = np.zeros(nb)
            e[self.boundary_index] = 1.0
            inj = inj - e * self.p_export
        self.p_injection = inj
        # ---- objective
        cost, self.v_pwl, pwl_cons = self._cost_expression()
        cons += pwl_cons
        penalty = 0.0
        base = self.base
        if self.load_bus.size:
            w = self.voll * base
            # quadratic tie-breaker sized on the case's own load at each bus
            eps = TIE_BREAK * w * np.maximum(self.pd0[self.load_bus], 1e-3) ** 2
            penalty = penalty + w * (self.p_shed_p @ self.v_shed) \
                + cp.sum(cp.multiply(eps, cp.square(self.v_shed)))
        if nbes:
            wdev = self.bes_deviation_penalty * base
            deg = np.array([u.degradation_cost for u in self.bes]) * base
            cost = cost + deg @ (self.v_ch + self.v_dis)
            penalty = penalty + wdev * cp.sum(cp.multiply(self.p_dev_w, self.v_dev)) \
                + TIE_BREAK * wdev * cp.sum_squares(cp.vec(self.v_dev, order="F"))
        net_cons, line_penalty = self._network()
        cons += net_cons
        penalty = penalty + line_penalty
        self.cost_expr, self.penalty_expr = cost, penalty
        self.problem = cp.Problem(cp.Minimize(cost + penalty), cons)

    def _cost_expression(self) -> tuple[cp.Expression, cp.Variable | None, list]:
        """Generation cost in $/h of the per-unit dispatch ``pg`` (PWL via an epigraph)."""
        c, base, pg = self.costs, self.base, self.v_pg
        quad = np.flatnonzero(c.c2 > 0)
        expr = (c.c1 * base) @ pg + float(np.sum(c.c0))
        if quad.size:
            expr = expr + cp.sum_squares(cp.multiply(np.sqrt(c.c2[quad]) * base, pg[quad]))
        if not c.pwl_gens:
            return expr, None, []
        y = cp.Variable(len(c.pwl_gens), name="pwl_cost")
        rows, gens, slopes, icpts = [], [], [], []
        for j, (k, m, b) in enumerate(zip(c.pwl_gens, c.pwl_slopes, c.pwl_intercepts)):
            rows += [j] * m.size
            gens += [k] * m.size
            slopes.append(m * base)
            icpts.append(b)
        seg = len(rows)
        Y = sp.csr_matrix((np.ones(seg), (np.arange(seg), rows)), shape=(seg, len(c.pwl_gens)))
        G = sp.csr_matrix((np.concatenate(slopes), (np.arange(seg), gens)),
                          shape=(seg, self.net.n_gen))
        return expr + cp.sum(y), y, [Y @ y >= G @ pg + np.concatenate(icpts)]

    def _network(self) -> tuple[list[cp.Constraint], cp.Expression]:
        raise NotImplementedError

    # ------------------------------------------------------------------ solving
    def reactances(self, dx: np.ndarray | Mapping[int, float] | None) -> np.ndarray:
        """In-service reactances for D-FACTS changes ``dx`` (device order, or {row: dx})."""
        x = self.net.x0.copy()
        if dx is None or len(self.dfacts) == 0:
            if dx is not None and len(dx):
                raise NetworkError("dx given but the OPF was built without D-FACTS lines")
            return x
        if isinstance(dx, Mapping):
            known = {d.row: k for k, d in enumerate(self.dfacts)}
            arr = np.zeros(len(self.dfacts))
            for row, val in dx.items():
                if row not in known:
                    raise NetworkError(f"branch row {row} carries no D-FACTS device in this OPF "
                                       f"(devices on rows {sorted(known)})")
                arr[known[row]] = val
        else:
            arr = np.asarray(dx, float).ravel()
            if arr.size != len(self.dfacts):
                raise NetworkError(f"dx has {arr.size} entries, the OPF has {len(self.dfacts)} "
                                   "D-FACTS devices")
        lo_ok, hi_ok = self._dx_limits
        # one test for the common case (NaN fails it too); the messages come from the details
        if not ((arr >= lo_ok) & (arr <= hi_ok)).all():
            if not np.isfinite(arr).all():
                raise NetworkError("dx contains NaN or Inf")
            lo, hi = self._dx_bounds
            k = int(np.flatnonzero((arr < lo - 1e-12) | (arr > hi + 1e-12))[0])
            raise NetworkError(f"dx = {arr[k]:g} on branch row {self.dfacts[k].row} is outside "
                               f"[{lo[k]:g}, {hi[k]:g}]")
        x[self.dfacts_pos] = self.net.x0[self.dfacts_pos] * (1.0 + arr)
        return x

    @functools.cached_property
    def _dx_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.array([d.dx_min for d in self.dfacts]),
                np.array([d.dx_max for d in self.dfacts]))

    @functools.cached_property
    def _upstream_no_load_cost(self) -> float:
        """The upstream generators' constant cost terms ($/h), not incurred when islanded."""
        return float(np.sum(self.costs.c0[self.upstream]))

    @functools.cached_property
    def _dx_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The accepted range of ``dx``: the devices' bounds widened by 1e-12."""
        lo, hi = self._dx_bounds
        return lo - 1e-12, hi + 1e-12

    @functools.cached_property
    def _bes_accepted(self) -> tuple[np.ndarray, np.ndarray]:
        """The largest set-point magnitude (MW) and state of charge (MWh) accepted per BES
        unit: the power limit and the capacity, widened by the tolerances of
        :meth:`set_parameters`."""
        p_max, e_max = self._bes_limits
        return p_max * (1 + 1e-9), e_max + 1e-9

    @functools.cached_property
    def _bes_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Per BES unit: its power limit (MW) and energy capacity (MWh)."""
        return (np.array([u.p_mw for u in self.bes], float),
                np.array([u.e_mwh for u in self.bes], float))

    @functools.cached_property
    def _bes_buses(self) -> np.ndarray:
        return np.array([u.bus for u in self.bes], dtype=np.int64)

    @functools.cached_property
    def _bes_wear(self) -> np.ndarray:
        return np.array([u.degradation_cost for u in self.bes], float)

    @functools.cached_property
    def _bes_constants(self) -> tuple[np.ndarray, ...]:
        """Per BES unit: the weight of a deviation against the set-point's direction (a
        charge-discharge round trip's loss), the mid-band SOC, and the two efficiencies."""
        b = self.bes
        return (np.array([2.0 / (u.eta_c * u.eta_d) for u in b]),
                np.array([0.5 * (u.soc_min + u.soc_max) * u.e_mwh for u in b]),
                np.array([u.eta_c for u in b]), np.array([u.eta_d for u in b]))

    def _set_network_parameters(self, x: np.ndarray) -> None:
        raise NotImplementedError

    def _set(self, param: cp.Parameter, value: np.ndarray | float) -> None:
        self.compiled.set_value(param, value)

    def _get(self, param: cp.Parameter) -> np.ndarray:
        return self.compiled.value(param)

    def set_parameters(self, *, dx: np.ndarray | Mapping[int, float] | None = None,
                       pd_mw: np.ndarray | None = None, qd_mvar: np.ndarray | None = None,
                       bes_mw: np.ndarray | None = None, soc_mwh: np.ndarray | None = None,
                       export_mw: float = 0.0, islanded: bool = False) -> np.ndarray:
        """Validate inputs (MATPOWER units) and load them into the parameters; returns x."""
        nb, nbes = self.net.n_bus, len(self.bes)
        x = self.reactances(dx)
        self._set_network_parameters(x)
        pd = (self.pd0 * self.base if pd_mw is None else _vector(pd_mw, nb, "pd_mw")) / self.base
        qd = (self.qd0 * self.base if qd_mvar is None else _vector(qd_mvar, nb, "qd_mvar")) \
            / self.base
        self._set(self.p_pd, pd)
        self._set(self.p_qd, qd)
        pd_load = pd[self.load_bus]
        positive = pd_load > 0
        self._set(self.p_shed_p, np.where(positive, pd_load, 0.0))
        self._set(self.p_shed_q, np.where(positive, qd[self.load_bus], 0.0))
        if nbes:
            setpoint_mw = np.zeros(nbes) if bes_mw is None else _vector(bes_mw, nbes, "bes_mw")
            p_ok, e_ok = self._bes_accepted
            # a set-point beyond the power limit is refused, never handed to the solver: its
            # deviation penalty would then dwarf every other term and wreck the numerics
            beyond = np.abs(setpoint_mw) > p_ok
            for k in (np.flatnonzero(beyond) if beyond.any() else ()):
                u = self.bes[k]
                raise NetworkError(f"BES {k} at bus {u.bus}: set-point {setpoint_mw[k]:g} MW "
                                   f"outside its range [{-u.p_mw:g}, {u.p_mw:g}] MW")
            setpoint = setpoint_mw / self.base
            self._bes_setpoint = setpoint
            self._set(self.p_ch_set, np.maximum(-setpoint, 0.0))
            self._set(self.p_dis_set, np.maximum(setpoint, 0.0))
            against, mid, _, _ = self._bes_constants
            weights = np.ones((4, nbes))
            weights[0] = np.where(setpoint > 0, against, 1.0)    # charging when told to discharge
            weights[2] = np.where(setpoint < 0, against, 1.0)    # discharging when told to charge
            self._set(self.p_dev_w, weights)
            soc = mid.copy() if soc_mwh is None else _vector(soc_mwh, nbes, "soc_mwh")
            outside = (soc < -1e-9) | (soc > e_ok)
            for k in (np.flatnonzero(outside) if outside.any() else ()):
                u = self.bes[k]
                raise NetworkError(f"BES {k} at bus {u.bus}: state of charge {soc[k]:g} MWh "
                                   f"outside [0, {u.e_mwh:g}]")
            self._set(self.p_soc, soc / self.base)
        elif bes_mw is not None and len(bes_mw):
            raise NetworkError("bes_mw given but the OPF was built without BES units")
        if export_mw and self.boundary_index is None:
            raise NetworkError("export_mw given but the OPF has no boundary bus")
        if not np.isfinite(export_mw):
            raise NetworkError("export_mw must be finite")
        self._set(self.p_export, float(export_mw) / self.base)
        self._set(self.p_upstream, 0.0 if islanded else 1.0)
        return x

    def solve(self, *, dx: np.ndarray | Mapping[int, float] | None = None,
              pd_mw: np.ndarray | None = None, qd_mvar: np.ndarray | None = None,
              bes_mw: np.ndarray | None = None, soc_mwh: np.ndarray | None = None,
              export_mw: float = 0.0, islanded: bool = False, ac_check: bool = True,
              ) -> OPFResult:
        """Re-solve the compiled OPF for these set-points; optionally AC-check the dispatch.

        Raises :class:`OPFInfeasibleError` (with the constraint family) or
        :class:`OPFSolverError`; otherwise the result carries the soft-constraint slacks.
        """
        x = self.set_parameters(dx=dx, pd_mw=pd_mw, qd_mvar=qd_mvar, bes_mw=bes_mw,
                                soc_mwh=soc_mwh, export_mw=export_mw, islanded=islanded)
        if self._limit_conflicts.size:
            conflict = self._generator_conflict()
            if conflict is not None:
                raise OPFInfeasibleError(f"{self.formulation.upper()} OPF infeasible: {conflict}",
                                         family="generator limits", status=cp.INFEASIBLE)
        out = self.compiled.solve()
        if out.status not in OK_STATUSES:
            self._raise_failure(out)
        result = self._result(out, x, islanded)
        if ac_check:
            from gridopt.opf.accheck import ac_check as run_check
            result.ac_check = run_check(self, result)
        return result

    def _raise_failure(self, out: SolveOutcome) -> None:
        family = self._diagnose()
        if out.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            raise OPFInfeasibleError(f"{self.formulation.upper()} OPF infeasible ({out.solver}): "
                                     f"{family}", family=family.split(":")[0], status=out.status)
        why = f": {out.message}" if out.message else ""
        raise OPFSolverError(f"{self.formulation.upper()} OPF solve failed with status "
                             f"'{out.status}' ({out.solver}, {out.iterations} iterations{why}); "
                             f"suspect: {family}", status=out.status)

    def _generator_conflict(self) -> str | None:
        """The first available generator whose PMIN exceeds its PMAX, described, or None
        (an upstream generator is unavailable, its limits scaled to 0, when islanded)."""
        up = float(self._get(self.p_upstream))
        for k in self._limit_conflicts:
            if up == 0.0 and np.isin(k, self.upstream):
                continue
            r = int(self.net.gen_rows[k])
            bus = int(self.case.bus_numbers[self.net.gen_bus[k]])
            return (f"generator limits: generator row {r + 1} at bus {bus} has PMIN = "
                    f"{self.pmin[k] * self.base:g} MW above PMAX = {self.pmax[k] * self.base:g} MW")
        return None

    def _diagnose(self) -> str:
        """Name the constraint family that most plausibly makes the problem infeasible."""
        conflict = self._generator_conflict()
        if conflict is not None:
            return conflict
        pd = float(np.sum(self._get(self.p_pd)))
        up = float(self._get(self.p_upstream))
        avail = np.ones(self.net.n_gen)
        avail[self.upstream] = up
        pmin_total = float(np.sum(self.pmin * avail))
        exp = float(self._get(self.p_export))
        bes_charge = sum(u.p_mw for u in self.bes) / self.base
        if pmin_total > pd + exp + bes_charge + 1e-9:
            return (f"generator limits: the generators' minimum output {pmin_total * self.base:.1f}"
                    f" MW exceeds what the load, export and BES charging can absorb "
                    f"({(pd + exp + bes_charge) * self.base:.1f} MW)")
        shortfall = self._supply_shortfall(avail, exp)
        if shortfall is not None:
            return shortfall
        for k, u in enumerate(self.bes):
            e = float(self._get(self.p_soc)[k]) * self.base
            lo, hi = u.soc_min * u.e_mwh, u.soc_max * u.e_mwh
            reach_lo = e - u.p_mw / u.eta_d * self.dt_h
            reach_hi = e + u.p_mw * u.eta_c * self.dt_h
            if reach_hi < lo - 1e-9 or reach_lo > hi + 1e-9:
                return (f"BES energy limits: unit {k} at bus {u.bus} starts at {e:.3f} MWh and "
                        f"cannot reach [{lo:.3f}, {hi:.3f}] MWh within one step")
        return self._diagnose_network()

    def _supply_shortfall(self, avail: np.ndarray, exp: float) -> str | None:
        """The supply balance, checked before any network constraint is blamed: what cannot be
        shed (the export and negative loads) against every generator at PMAX (the upstream ones
        only if connected) and every BES discharging at its power limit. None if it holds."""
        pd = self._get(self.p_pd)
        fixed = float(np.sum(pd[self.live]) - np.sum(self._get(self.p_shed_p)))
        supply = float(np.sum(np.minimum(self.pmax, OPF_DATA_LIMIT) * avail)) \
            + sum(u.p_mw for u in self.bes) / self.base
        if exp + fixed <= supply + 1e-9:
            return None
        base = self.base
        what = f"an export of {exp * base:.1f} MW" if exp else "the load that cannot be shed"
        return (f"supply shortfall: {what} needs {(exp + fixed) * base:.1f} MW with every "
                f"load shed, above the total generation capacity of {supply * base:.1f} MW "
                "(every available generator at PMAX, every BES discharging at its limit)")

    def _diagnose_network(self) -> str:
        return "network constraints (angle-difference or voltage limits)"

    def _result(self, out: SolveOutcome, x: np.ndarray, islanded: bool) -> OPFResult:
        net, base = self.net, self.base
        val = out.values
        pg = val[self.v_pg.id] * base
        pg[np.abs(pg) < 1e-7] = 0.0
        pg_all = np.zeros(net.case.n_gen)
        pg_all[net.gen_rows] = pg
        shed = np.zeros(net.n_bus)
        if self.load_bus.size:
            # clipped to [0, 1] (np.minimum/np.maximum: np.clip's wrapper costs more than the
            # arithmetic; they differ only in the sign of a zero, which the next line sets)
            frac = np.minimum(np.maximum(val[self.v_shed.id], 0.0), 1.0)
            frac[frac < 1e-9] = 0.0
            shed[self.load_bus] = frac * self._get(self.p_shed_p) * base
        nbes = len(self.bes)
        if nbes:
            ch = np.maximum(val[self.v_ch.id], 0) * base
            dis = np.maximum(val[self.v_dis.id], 0) * base
            _, _, eta_c, eta_d = self._bes_constants
            soc = self._get(self.p_soc) * base
            setp = self._bes_setpoint * base
            p_net = dis - ch
            dev = p_net - setp
            dev[np.abs(dev) < 1e-7] = 0.0
            soc_next = soc + self.dt_h * (eta_c * ch - dis / eta_d)
        else:
            ch = dis = soc = setp = p_net = dev = soc_next = np.zeros(0)
        bes = BESDispatch(bus=self._bes_buses.copy(),
                          setpoint_mw=setp, p_mw=p_net, deviation_mw=dev, charge_mw=ch,
                          discharge_mw=dis, soc_mwh=soc, soc_next_mwh=soc_next)
        gen_cost = self.costs.value(pg)
        if islanded and self.upstream.size:
            # the upstream generators are disconnected: their no-load cost is not incurred
            gen_cost -= self._upstream_no_load_cost
        wear = 0.0
        for w, c, d in zip(self._bes_wear.tolist(), ch.tolist(), dis.tolist()):
            wear += w * (c + d)             # the same sum, term by term, as over the units
        objective = gen_cost + wear
        res = OPFResult(status=out.status, formulation=self.formulation, solver=out.solver,
                        objective=objective, generation_cost=gen_cost,
                        penalty=max(0.0, float(out.objective - objective)), pg=pg_all,
                        shed_mw=shed,
                        line_slack_mw=np.zeros(net.case.n_branch),
                        flow_mw=np.zeros(net.case.n_branch), bes=bes,
                        export_mw=float(self._get(self.p_export)) * base, islanded=islanded,
                        solve_time_s=out.solve_time, iterations=out.iterations, reactance=x)
        self._network_result(out, res)
        return res

    def _network_result(self, out: SolveOutcome, res: OPFResult) -> None:
        raise NotImplementedError


def _checked_band(v_band: tuple[float, float] | None) -> tuple[float, float] | None:
    """``(lo, hi)`` as floats with ``0 < lo < hi`` finite, or None; NetworkError otherwise."""
    if v_band is None:
        return None
    try:
        lo, hi = (float(v) for v in v_band)
    except (TypeError, ValueError):
        raise NetworkError(f"v_band must be a pair (lo, hi) of voltages in p.u., got "
                           f"{v_band!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo < hi):
        raise NetworkError(f"v_band ({lo:g}, {hi:g}) must satisfy 0 < lo < hi, both finite (p.u.)")
    return lo, hi


def voltage_limits(case: Case, v_band: tuple[float, float] | None = None,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per-bus voltage limits in p.u. (case bus order): the case's ``VMIN``/``VMAX`` columns,
    or ``v_band`` on every bus when given. ``VMAX = Inf`` stays Inf (no upper limit)."""
    n = case.n_bus
    if v_band is not None:
        return np.full(n, float(v_band[0])), np.full(n, float(v_band[1]))
    return case.bus[:, idx.VMIN].astype(float).copy(), case.bus[:, idx.VMAX].astype(float).copy()


def _vector(value: np.ndarray, n: int, name: str) -> np.ndarray:
    """``value`` as a flat float array of ``n`` finite entries (NetworkError otherwise)."""
    arr = np.asarray(value, float).ravel()
    if arr.size != n:
        raise NetworkError(f"{name} has {arr.size} entries, expected {n}")
    if not np.isfinite(arr).all():
        raise NetworkError(f"{name} contains NaN or Inf")
    return arr
