"""Network physics built once from a :class:`~gridopt.cases.Case`: indices, admittances, B-matrices.

:class:`Network` fixes what does not change during a run — which elements are in service, the
bus types, the incidence matrices, the sparsity patterns of ``Ybus``, ``Yf``, ``Yt`` and the DC
``Bbus``/``Bf`` — so that a change of branch reactances (D-FACTS, ``x_l = x_l0 + dx_l``) only
refills the value arrays of those matrices (:meth:`Network.admittance`, :meth:`Network.dc_matrices`)
instead of rebuilding them. Buses keep the case's row order (internal index = row of
``case.bus``); generators and branches are indexed by their position among the in-service ones
(``gen_rows``, ``branch_rows`` map back to case rows).

Formulas are MATPOWER's (``makeYbus``, ``makeBdc``): series admittance ``ys = 1/(r + jx)``,
line charging ``b``, complex tap ``t = ratio * exp(j*shift)`` on the from side.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from gridopt import idx
from gridopt.cases.case import Case
from gridopt.errors import CaseDataError, NetworkError
from gridopt.sparse_util import FixedPattern, PartialRefill, branch_refill_kernel

# MATPOWER's OPF ignores branch ratings at or above 1e10 MVA (opf_setup); so do ours, and so
# does an infinite rating (MATPOWER's 0 = unlimited)
RATE_UNLIMITED_MVA = 1e10


@dataclass(frozen=True)
class BusTypes:
    """Reference, PV and PQ bus indices as the power flow uses them (MATPOWER's ``bustypes``)."""

    ref: np.ndarray
    pv: np.ndarray
    pq: np.ndarray


def bus_types(types: np.ndarray, gen_bus: np.ndarray) -> BusTypes:
    """Classify buses: a PV or reference bus needs an in-service generator, else it is PQ.

    If no reference bus keeps a generator, the first PV bus becomes the reference, as MATPOWER
    does. Isolated buses (type 4) are in none of the three sets.
    """
    has_gen = np.zeros(types.shape[0], dtype=bool)
    has_gen[gen_bus] = True
    ref = np.flatnonzero((types == idx.REF) & has_gen)
    pv = np.flatnonzero((types == idx.PV) & has_gen)
    pq = np.flatnonzero((types == idx.PQ) | (((types == idx.PV) | (types == idx.REF)) & ~has_gen))
    if ref.size == 0:
        if pv.size == 0:
            raise CaseDataError("no reference bus with an in-service generator and no PV bus "
                                "to take its place")
        ref, pv = pv[:1], pv[1:]
    return BusTypes(ref=ref, pv=pv, pq=np.sort(pq))


class Network:
    """In-service elements of a case, their incidence matrices and fixed sparsity patterns."""

    def __init__(self, case: Case) -> None:
        case.validate()          # the arrays may have been changed since the case was read
        self.case = case
        self.base_mva = float(case.base_mva)
        bus, gen, br = case.bus, case.gen, case.branch
        self.n_bus = case.n_bus
        row_of = {int(b): i for i, b in enumerate(case.bus_numbers)}
        self.types = bus[:, idx.BUS_TYPE].astype(int)
        live = self.types != idx.NONE

        gbus_all = np.array([row_of[int(b)] for b in gen[:, idx.GEN_BUS]], dtype=np.int64)
        gen_on = (gen[:, idx.GEN_STATUS] > 0) & live[gbus_all] if case.n_gen else np.zeros(0, bool)
        self.gen_rows = np.flatnonzero(gen_on)
        self.gen_bus = gbus_all[self.gen_rows]
        self.n_gen = self.gen_rows.size

        f_all = np.array([row_of[int(b)] for b in br[:, idx.F_BUS]], dtype=np.int64)
        t_all = np.array([row_of[int(b)] for b in br[:, idx.T_BUS]], dtype=np.int64)
        br_on = (br[:, idx.BR_STATUS] > 0) & live[f_all] & live[t_all]
        loops = br_on & (f_all == t_all)
        if loops.any():
            r = int(np.flatnonzero(loops)[0])
            raise CaseDataError(f"branch row {r + 1} connects bus {int(br[r, idx.F_BUS])} to "
                                "itself", path=case.source, line=case.line_of("branch", r),
                                field="mpc.branch")
        self.branch_rows = np.flatnonzero(br_on)
        self.f = f_all[self.branch_rows]
        self.t = t_all[self.branch_rows]
        self.n_branch = self.branch_rows.size
        on = br[self.branch_rows]
        self.r = on[:, idx.BR_R].copy()
        self.x0 = on[:, idx.BR_X].copy()
        self.b_charging = on[:, idx.BR_B].copy()
        ratio = np.where(on[:, idx.TAP] == 0, 1.0, on[:, idx.TAP])
        self.shift_rad = np.deg2rad(on[:, idx.SHIFT])
        self.tap_ratio = ratio
        self.tap = ratio * np.exp(1j * self.shift_rad)
        rate = on[:, idx.RATE_A]
        # p.u.; 0 means unlimited (MATPOWER), and so do Inf and ratings >= 1e10 MVA
        self.rate_a = np.where(rate < RATE_UNLIMITED_MVA, rate, 0.0) / self.base_mva
        self.angmin = np.deg2rad(on[:, idx.ANGMIN])
        self.angmax = np.deg2rad(on[:, idx.ANGMAX])
        self.ysh = (bus[:, idx.GS] + 1j * bus[:, idx.BS]) / self.base_mva

        nb, nl, ng = self.n_bus, self.n_branch, self.n_gen
        rows = np.arange(nl)
        self.Cf = sp.csr_matrix((np.ones(nl), (rows, self.f)), shape=(nl, nb))
        self.Ct = sp.csr_matrix((np.ones(nl), (rows, self.t)), shape=(nl, nb))
        self.Cg = sp.csr_matrix((np.ones(ng), (self.gen_bus, np.arange(ng))), shape=(nb, ng))
        self.bus_types = bus_types(self.types, self.gen_bus)
        self._check_per_unit()
        self._build_patterns()

    def _check_per_unit(self) -> None:
        """Everything the physics uses must stay finite once converted to per unit (a valid
        case can still overflow: PD = 1e308 MW on baseMVA = 0.01, a tap ratio of 1e-300)."""
        case, base = self.case, self.base_mva
        checks = [("bus", np.arange(self.n_bus), case.bus, col, name) for col, name in
                  ((idx.PD, "PD"), (idx.QD, "QD"), (idx.GS, "GS"), (idx.BS, "BS"))]
        checks += [("gen", self.gen_rows, case.gen, col, name) for col, name in
                   ((idx.PG, "PG"), (idx.QG, "QG"))]
        for matrix, rows, data, col, name in checks:
            with np.errstate(over="ignore"):
                bad = ~np.isfinite(data[rows, col] / base)
            if bad.any():
                r = int(rows[np.flatnonzero(bad)[0]])
                case._fail(matrix, r, name, f"{data[r, col]:g} is not finite in per unit "
                           f"(divided by baseMVA = {base:g})")
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            y = np.vstack(self.branch_admittances())
        bad = ~np.all(np.isfinite(y), axis=0)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            r = int(self.branch_rows[k])
            b = case.branch[r]
            with np.errstate(all="ignore"):
                series_ok = np.isfinite(1.0 / (self.r[k] + 1j * self.x0[k]))
            case._fail("branch", r, "TAP" if series_ok else "BR_X",
                       f"the branch admittance is not finite (r = {b[idx.BR_R]:g}, x = "
                       f"{b[idx.BR_X]:g}, b = {b[idx.BR_B]:g}, tap = {b[idx.TAP]:g}): "
                       f"{'tap ratio' if series_ok else 'impedance'} out of range")

    @functools.cached_property
    def islands(self) -> tuple[int, np.ndarray]:
        """``(count, label per bus)``: the connected components of the buses that are not
        isolated (BUS_TYPE 4) over in-service branches; isolated buses get label -1."""
        live = np.flatnonzero(self.types != idx.NONE)
        pos = np.full(self.n_bus, -1)
        pos[live] = np.arange(live.size)
        g = sp.csr_matrix((np.ones(self.n_branch), (pos[self.f], pos[self.t])),
                          shape=(live.size, live.size))
        count, lab = connected_components(g, directed=False)
        labels = np.full(self.n_bus, -1)
        labels[live] = lab
        return int(count), labels

    def unreferenced_islands(self, ref: np.ndarray | None = None) -> list[np.ndarray]:
        """Bus indices of every island without a reference bus (``ref``: default the
        network's reference buses; that answer is cached)."""
        if ref is None:
            return self._unreferenced
        count, labels = self.islands
        has_ref = np.zeros(count, bool)
        has_ref[labels[ref][labels[ref] >= 0]] = True
        return [np.flatnonzero(labels == k) for k in np.flatnonzero(~has_ref)]

    @functools.cached_property
    def _unreferenced(self) -> list[np.ndarray]:
        return self.unreferenced_islands(self.bus_types.ref)

    # ------------------------------------------------------------------ index helpers
    def branch_positions(self, case_rows: np.ndarray | list[int]) -> np.ndarray:
        """Positions among in-service branches of the given case branch rows (0-based)."""
        pos = np.full(self.case.n_branch, -1, dtype=np.int64)
        pos[self.branch_rows] = np.arange(self.n_branch)
        rows = np.atleast_1d(np.asarray(case_rows, dtype=np.int64))
        if rows.size and (rows.min() < 0 or rows.max() >= self.case.n_branch):
            bad = rows[(rows < 0) | (rows >= self.case.n_branch)][0]
            raise NetworkError(f"branch row {bad + 1} does not exist (the case has "
                               f"{self.case.n_branch} branches)")
        out = pos[rows]
        if (out < 0).any():
            bad = rows[out < 0][0]
            raise NetworkError(f"branch row {bad + 1} is out of service")
        return out

    def reactances(self, dx_frac: dict[int, float] | None = None) -> np.ndarray:
        """In-service reactances with D-FACTS changes ``{case_row: dx/x0}`` applied."""
        x = self.x0.copy()
        if dx_frac:
            pos = self.branch_positions(list(dx_frac))
            x[pos] = self.x0[pos] * (1.0 + np.fromiter(dx_frac.values(), float))
        return x

    # ------------------------------------------------------------------ patterns
    def _build_patterns(self) -> None:
        """Fix the CSR patterns of Ybus (all diagonals kept), Yf, Yt, Bbus and Bf once."""
        nb, nl = self.n_bus, self.n_branch
        f, t, lines, buses = self.f, self.t, np.arange(nl), np.arange(nb)
        # Ybus (and Bbus) values: [Yff (f,f), Yft (f,t), Ytf (t,f), Ytt (t,t), Ysh (i,i)]
        er = np.concatenate([f, f, t, t, buses])
        ec = np.concatenate([f, t, f, t, buses])
        n_src = 4 * nl + nb
        self.ybus_pattern = FixedPattern(er, ec, np.arange(n_src), np.ones(n_src), (nb, nb),
                                         n_src, diagonal=True)
        self.ybus_rows, self.ybus_cols = self.ybus_pattern.rows, self.ybus_pattern.cols
        self.ybus_diag = self.ybus_pattern.position(buses, buses)
        # Yf / Yt (and Bf): values [from-end (l, f), to-end (l, t)]
        self.branch_pattern = FixedPattern(np.r_[lines, lines], np.r_[f, t], np.arange(2 * nl),
                                           np.ones(2 * nl), (nl, nb), 2 * nl)

    # ------------------------------------------------------------------ matrices
    def branch_admittances(self, x: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Per-branch ``(Yff, Yft, Ytf, Ytt)`` of the pi model for reactances ``x`` (p.u.)."""
        x = self.x0 if x is None else x
        r, b, tap = self.r, self.b_charging, self.tap
        ys = 1.0 / (r + 1j * x)
        ytt = ys + 0.5j * b
        yff = ytt / (tap * np.conj(tap))
        yft = -ys / np.conj(tap)
        ytf = -ys / tap
        return yff, yft, ytf, ytt

    def admittance(self, x: np.ndarray | None = None,
                   out: tuple[sp.csr_matrix, ...] | None = None
                   ) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
        """``(Ybus, Yf, Yt)`` for in-service reactances ``x`` (default: the case's ``x0``).

        The patterns are fixed at construction; only the value arrays are computed here. Pass
        ``out`` (matrices an earlier call returned, owned by the caller) to refill them in
        place.
        """
        yff, yft, ytf, ytt = self.branch_admittances(x)
        o = out or (None, None, None)
        ybus = self.ybus_pattern.matrix(np.concatenate([yff, yft, ytf, ytt, self.ysh]), o[0])
        yf = self.branch_pattern.matrix(np.r_[yff, yft], o[1])
        yt = self.branch_pattern.matrix(np.r_[ytf, ytt], o[2])
        return ybus, yf, yt

    @functools.cached_property
    def _ybus_refill(self) -> PartialRefill:
        """Which ``Ybus`` entries each branch's admittances reach (see :class:`Admittances`)."""
        nl = self.n_branch
        return PartialRefill(self.ybus_pattern,
                             np.c_[np.arange(nl), np.arange(nl) + nl, np.arange(nl) + 2 * nl,
                                   np.arange(nl) + 3 * nl])

    @functools.cached_property
    def _branch_positions_yf(self) -> tuple[np.ndarray, np.ndarray]:
        """Data positions of ``(l, f_l)`` and ``(l, t_l)`` in the ``Yf``/``Yt`` pattern."""
        lines = np.arange(self.n_branch)
        bp = self.branch_pattern
        return bp.position(lines, self.f), bp.position(lines, self.t)

    def dc_susceptance(self, x: np.ndarray | None = None) -> np.ndarray:
        """DC branch susceptances ``b = 1 / (x * ratio)`` (MATPOWER's ``makeBdc``)."""
        x = self.x0 if x is None else x
        if np.any(x == 0):
            bad = int(self.branch_rows[np.flatnonzero(x == 0)[0]])
            raise NetworkError(f"branch row {bad + 1} has zero reactance: the DC model needs "
                               "x != 0")
        return 1.0 / (x * self.tap_ratio)

    def dc_matrices(self, x: np.ndarray | None = None) -> tuple[sp.csr_matrix, sp.csr_matrix,
                                                                   np.ndarray, np.ndarray]:
        """``(Bbus, Bf, Pbusinj, Pfinj)`` of the DC model (MATPOWER's ``makeBdc``), p.u."""
        b = self.dc_susceptance(x)
        bbus = self.ybus_pattern.matrix(np.concatenate([b, -b, -b, b, np.zeros(self.n_bus)]))
        bf = self.branch_pattern.matrix(np.r_[b, -b])
        pfinj = -b * self.shift_rad
        pbusinj = self.Cf.T @ pfinj - self.Ct.T @ pfinj
        return bbus, bf, pbusinj, pfinj

    # ------------------------------------------------------------------ injections
    def gen_setpoints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """In-service generators' ``(Pg, Qg, Vg)`` from the case, p.u."""
        g = self.case.gen[self.gen_rows]
        return g[:, idx.PG] / self.base_mva, g[:, idx.QG] / self.base_mva, g[:, idx.VG].copy()

    def loads(self) -> tuple[np.ndarray, np.ndarray]:
        """Bus loads ``(Pd, Qd)`` from the case, p.u."""
        b = self.case.bus
        return b[:, idx.PD] / self.base_mva, b[:, idx.QD] / self.base_mva

    def initial_voltage(self, vg: np.ndarray | None = None,
                        controls: np.ndarray | None = None) -> np.ndarray:
        """MATPOWER's start: the case's ``Vm, Va``, with the buses of voltage-controlling
        generators (``controls``, default: those at PV and reference buses) at their ``Vg``."""
        b = self.case.bus
        v0 = b[:, idx.VM] * np.exp(1j * np.deg2rad(b[:, idx.VA]))
        vg = self.gen_setpoints()[2] if vg is None else vg
        if controls is None:
            bt = self.bus_types
            controls = np.isin(self.gen_bus, np.r_[bt.pv, bt.ref])
        k = np.flatnonzero(controls)
        # the last generator listed at a bus sets its voltage, as in MATPOWER
        v0[self.gen_bus[k]] = vg[k] * np.exp(1j * np.angle(v0[self.gen_bus[k]]))
        return v0


class Admittances:
    """``Ybus``, ``Yf``, ``Yt`` and the per-branch ``(Yff, Yft, Ytf, Ytt)`` of a network at
    reactances ``x``, kept up to date by :meth:`set`.

    A D-FACTS step changes the reactances of a few branches: :meth:`set` then recomputes those
    branches' admittances and only the matrix entries they reach (each from its whole row of
    the pattern's linear map, so every entry equals what :meth:`Network.admittance` gives, to
    the last bit). The matrices and arrays are refilled in place: references to them stay
    valid and follow every :meth:`set`. The other branch data (resistance, charging, taps)
    are the network's at construction.
    """

    #: above this fraction of changed branches everything is refilled at once
    PARTIAL_FRACTION = 0.25

    def __init__(self, net: Network, x: np.ndarray | None = None) -> None:
        self.net = net
        self.x = np.array(net.x0 if x is None else x, float)
        self.yff, self.yft, self.ytf, self.ytt = net.branch_admittances(self.x)
        self._values = np.concatenate([self.yff, self.yft, self.ytf, self.ytt, net.ysh])
        self.ybus, self.yf, self.yt = net.admittance(self.x)
        self._mark = np.zeros(self.ybus.nnz, np.int8)
        # the branch data the refill reads, contiguous (the network's, at construction)
        self._r, self._b = net.r.copy(), net.b_charging.copy()
        self._tap_re, self._tap_im = net.tap.real.copy(), net.tap.imag.copy()

    def set(self, x: np.ndarray | None) -> bool:
        """Follow reactances ``x`` (``None``: the case's); returns whether anything changed."""
        net = self.net
        x = net.x0 if x is None else np.asarray(x, float)
        if x.shape != self.x.shape:
            raise NetworkError(f"x has {x.size} entries, the network {self.x.size} in-service "
                               "branches")
        if np.array_equal(x, self.x):          # nothing moved: no kernel call (nor its load,
            return False                       # a one-shot power flow's largest cost)
        nl = net.n_branch
        kernel = branch_refill_kernel()
        if kernel is not None:
            refill = net._ybus_refill
            pf, pt = net._branch_positions_yf
            n = kernel(x, self.x, self._r, self._b, self._tap_re, self._tap_im, self.yff,
                       self.yft, self.ytf, self.ytt,
                       self._values, self.yf.data, self.yt.data, pf, pt, refill._g_ptr,
                       refill._g_pos, refill.indptr, refill.indices, refill.coef,
                       self.ybus.data, self._mark, int(self.PARTIAL_FRACTION * nl))
            if n <= self.PARTIAL_FRACTION * nl:
                return n > 0
        # many branches changed (or no numba): everything refilled at once
        if not np.any(x != self.x):
            return False
        yff, yft, ytf, ytt = net.branch_admittances(x)
        self.yff[:], self.yft[:], self.ytf[:], self.ytt[:] = yff, yft, ytf, ytt
        self._values[:4 * nl] = np.concatenate([yff, yft, ytf, ytt])
        net.admittance(x, out=(self.ybus, self.yf, self.yt))
        self.x[:] = x
        return True
