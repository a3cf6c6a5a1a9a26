"""The network data of one case, in MATPOWER's layout and units.

A :class:`Case` holds the four MATPOWER matrices exactly as read (MW, MVAr, p.u. impedances on
``base_mva``, degrees) plus the file lines each row came from, so that a data error can point at
the line a user must fix. It is plain data: the admittance matrices, power flow and OPF are built
from it elsewhere (PowerModels' separation of data, formulation and problem).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from gridopt import idx
from gridopt.errors import CaseDataError

BUS_FIELDS = ("BUS_I", "BUS_TYPE", "PD", "QD", "GS", "BS", "BUS_AREA", "VM", "VA", "BASE_KV",
              "ZONE", "VMAX", "VMIN")
GEN_FIELDS = ("GEN_BUS", "PG", "QG", "QMAX", "QMIN", "VG", "MBASE", "GEN_STATUS", "PMAX", "PMIN",
              "PC1", "PC2", "QC1MIN", "QC1MAX", "QC2MIN", "QC2MAX", "RAMP_AGC", "RAMP_10",
              "RAMP_30", "RAMP_Q", "APF")
BRANCH_FIELDS = ("F_BUS", "T_BUS", "BR_R", "BR_X", "BR_B", "RATE_A", "RATE_B", "RATE_C", "TAP",
                 "SHIFT", "BR_STATUS", "ANGMIN", "ANGMAX")
GEN_NCOLS, BRANCH_NCOLS, BUS_NCOLS = len(GEN_FIELDS), len(BRANCH_FIELDS), len(BUS_FIELDS)


@dataclass
class Case:
    """One MATPOWER case: ``bus``, ``gen``, ``branch`` and optional ``gencost`` matrices.

    ``gen`` is padded to MATPOWER's 21 columns and ``branch`` to 13 (angle limits default to
    +-360 degrees, MATPOWER's "no limit"); extra result columns of solved cases are dropped.
    ``lines`` maps a matrix name to the 1-based file line of each of its rows (empty when the
    case was built in memory).
    """

    name: str
    base_mva: float
    bus: np.ndarray
    gen: np.ndarray
    branch: np.ndarray
    gencost: np.ndarray | None = None
    bus_names: list[str] | None = None
    source: str | None = None
    lines: dict[str, list[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.bus = _as_matrix(self.bus, BUS_NCOLS, "bus", self)
        self.gen = _pad(_as_matrix(self.gen, idx.GEN_NCOLS_MIN, "gen", self), GEN_NCOLS)
        branch = _as_matrix(self.branch, idx.BRANCH_NCOLS_MIN, "branch", self)
        had_angles = branch.shape[1] > idx.ANGMAX
        branch = _pad(branch, BRANCH_NCOLS)
        if not had_angles:
            branch[:, idx.ANGMIN], branch[:, idx.ANGMAX] = -360.0, 360.0
        self.branch = branch
        if self.gencost is not None:
            self.gencost = np.array(self.gencost, dtype=float, ndmin=2)
        self.bus = self.bus[:, :BUS_NCOLS].copy()
        self.validate()

    # ------------------------------------------------------------------ sizes and lookups
    @property
    def n_bus(self) -> int:
        return self.bus.shape[0]

    @property
    def n_gen(self) -> int:
        return self.gen.shape[0]

    @property
    def n_branch(self) -> int:
        return self.branch.shape[0]

    @property
    def bus_numbers(self) -> np.ndarray:
        """MATPOWER bus numbers (``BUS_I``) as integers, in row order."""
        return self.bus[:, idx.BUS_I].astype(np.int64)

    def bus_index(self, numbers: np.ndarray | list[int] | int) -> np.ndarray:
        """Row indices of the buses with the given MATPOWER numbers (raises on an unknown one)."""
        lookup = {int(b): i for i, b in enumerate(self.bus_numbers)}
        arr = np.atleast_1d(np.asarray(numbers))
        out = np.empty(arr.size, dtype=np.int64)
        for k, b in enumerate(arr.ravel()):
            try:
                key = int(b)
                hit = lookup.get(key) if key == b else None
            except (TypeError, ValueError, OverflowError):   # NaN, Inf, not a number
                key, hit = b, None
            if hit is None:
                raise CaseDataError(f"bus {key if key == b else b} is not in the case",
                                    path=self.source)
            out[k] = hit
        return out

    def copy(self) -> Case:
        """A deep copy, safe to modify."""
        return copy.deepcopy(self)

    # ------------------------------------------------------------------ checks
    def line_of(self, matrix: str, row: int) -> int | None:
        """File line of ``matrix`` row ``row`` (0-based), if the case came from a file."""
        rows = self.lines.get(matrix)
        return rows[row] if rows is not None and row < len(rows) else None

    def _fail(self, matrix: str, row: int, column: str, message: str) -> None:
        raise CaseDataError(f"{matrix} row {row + 1}, column {column}: {message}",
                            path=self.source, line=self.line_of(matrix, row),
                            field=f"mpc.{matrix}")

    def validate(self) -> None:
        """Check the data a power flow or OPF relies on; raise :class:`CaseDataError` if not.

        Checks: a base MVA in :data:`BASE_MVA_RANGE`; unique positive integer bus numbers up
        to 2^53 (a double holds them exactly); known bus types; a reference bus; generators
        and branches that name existing buses; in-service branches with a non-zero impedance;
        every field within its range (:data:`FIELD_RULES`: finite, except where MATPOWER's
        ``Inf`` means "no limit": ``QMAX``/``PMAX``/``RATE_*``/``VMAX``/``ANGMAX`` = +Inf,
        ``QMIN``/``PMIN``/``ANGMIN`` = -Inf); ``QMAX >= QMIN``, ``VMAX >= VMIN`` and ``ANGMIN
        <= ANGMAX`` where both are limits; well-formed cost rows (count, model, coefficient
        count, finite coefficients, increasing piecewise-linear breakpoints); no NaN where a
        number is needed. ``PMIN > PMAX`` is accepted (MATPOWER does): an OPF reports it as a
        generator-limit infeasibility naming the generator.
        """
        lo, hi = BASE_MVA_RANGE
        if not (lo <= self.base_mva <= hi):       # also NaN
            raise CaseDataError(f"baseMVA must be a positive number in [{lo:g}, {hi:g}] MVA, "
                                f"got {self.base_mva}", path=self.source, field="mpc.baseMVA")
        for matrix, data, fields in (("bus", self.bus, BUS_FIELDS), ("gen", self.gen, GEN_FIELDS),
                                     ("branch", self.branch, BRANCH_FIELDS)):
            bad = np.argwhere(np.isnan(data[:, :len(fields)]))
            if bad.size:
                r, c = bad[0]
                self._fail(matrix, int(r), fields[c], "NaN is not a valid value")
        if self.n_bus == 0:
            raise CaseDataError("the case has no buses", path=self.source, field="mpc.bus")
        numbers = self.bus[:, idx.BUS_I]
        bad = np.flatnonzero(~np.isfinite(numbers) | (numbers != np.floor(numbers))
                             | (numbers <= 0) | (numbers > MAX_BUS_NUMBER))
        if bad.size:
            r = int(bad[0])
            self._fail("bus", r, "BUS_I", f"bus number {numbers[r]:g} is not a positive integer "
                       f"up to 2^53 = {MAX_BUS_NUMBER}")
        uniq, counts = np.unique(numbers, return_counts=True)
        if (counts > 1).any():
            dup = uniq[counts > 1][0]
            rows = np.flatnonzero(numbers == dup)
            self._fail("bus", int(rows[1]), "BUS_I",
                       f"bus number {int(dup)} appears twice "
                       f"(rows {rows[0] + 1} and {rows[1] + 1})")
        types = self.bus[:, idx.BUS_TYPE]
        bad = np.flatnonzero(~np.isin(types, (idx.PQ, idx.PV, idx.REF, idx.NONE)))
        if bad.size:
            r = int(bad[0])
            self._fail("bus", r, "BUS_TYPE", f"{types[r]:g} is not a bus type "
                       "(1 = PQ, 2 = PV, 3 = reference, 4 = isolated)")
        if not (types == idx.REF).any():
            raise CaseDataError("no reference bus (BUS_TYPE = 3)", path=self.source,
                                field="mpc.bus")
        for matrix, data, col, name in (("gen", self.gen, idx.GEN_BUS, "GEN_BUS"),
                                        ("branch", self.branch, idx.F_BUS, "F_BUS"),
                                        ("branch", self.branch, idx.T_BUS, "T_BUS")):
            bad = np.flatnonzero(~np.isin(data[:, col], uniq))
            if bad.size:
                r = int(bad[0])
                self._fail(matrix, r, name, f"bus {data[r, col]:g} is not in mpc.bus")
        for matrix, data, fields in (("bus", self.bus, BUS_FIELDS), ("gen", self.gen, GEN_FIELDS),
                                     ("branch", self.branch, BRANCH_FIELDS)):
            for col, rule in FIELD_RULES[matrix].items():
                self._check_field(matrix, data, col, fields[col], rule)
        self._check_pairs()
        on = self.branch[:, idx.BR_STATUS] > 0
        zero_z = on & (self.branch[:, idx.BR_R] == 0) & (self.branch[:, idx.BR_X] == 0)
        if zero_z.any():
            r = int(np.flatnonzero(zero_z)[0])
            self._fail("branch", r, "BR_X", "in-service branch with zero impedance (r = x = 0)")
        if self.gencost is not None:
            self._validate_gencost()

    def _check_field(self, matrix: str, data: np.ndarray, col: int, name: str,
                     rule: _Rule) -> None:
        """One column against its :class:`_Rule`; the first bad row raises."""
        v = data[:, col]
        if rule.values is not None:
            bad = ~np.isin(v, rule.values)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                allowed = " or ".join(f"{x:g}" for x in rule.values)
                self._fail(matrix, r, name, f"{v[r]:g} is not a valid value (must be {allowed}: "
                           f"{rule.meaning})")
            return
        inf_ok = (np.isposinf(v) & rule.pos_inf) | (np.isneginf(v) & rule.neg_inf)
        bad = ~np.isfinite(v) & ~inf_ok
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            if np.isinf(v[r]) and (rule.pos_inf or rule.neg_inf):
                meaning = "no upper limit" if rule.pos_inf else "no lower limit"
                sign = "+Inf" if rule.pos_inf else "-Inf"
                self._fail(matrix, r, name, f"{v[r]:g} is impossible here (only {sign} is "
                           f"allowed: it means {meaning})")
            self._fail(matrix, r, name, f"{v[r]:g} is not a valid value: {name} must be finite")
        if rule.lo is not None:
            bad = (v < rule.lo) | ((v == rule.lo) & rule.lo_open)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                op = ">" if rule.lo_open else ">="
                self._fail(matrix, r, name, f"{v[r]:g} is out of range: {name} must be "
                           f"{op} {rule.lo:g} ({rule.meaning})")
        if rule.hi is not None:
            bad = (v > rule.hi) | ((v == rule.hi) & rule.hi_open)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                op = "<" if rule.hi_open else "<="
                self._fail(matrix, r, name, f"{v[r]:g} is out of range: {name} must be "
                           f"{op} {rule.hi:g} ({rule.meaning})")

    def _check_pairs(self) -> None:
        """Upper limits not below lower limits (where both are limits)."""
        g, b, br = self.gen, self.bus, self.branch
        for matrix, data, hi, lo, hname, lname in (
                ("gen", g, idx.QMAX, idx.QMIN, "QMAX", "QMIN"),
                ("bus", b, idx.VMAX, idx.VMIN, "VMAX", "VMIN")):
            bad = data[:, hi] < data[:, lo]
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                self._fail(matrix, r, hname, f"{hname} = {data[r, hi]:g} is below {lname} = "
                           f"{data[r, lo]:g}")
        amin, amax = br[:, idx.ANGMIN], br[:, idx.ANGMAX]
        # MATPOWER: 0 or beyond +-360 degrees is no limit; compare only real limits
        has_lo = (amin != 0) & (amin > -360)
        has_hi = (amax != 0) & (amax < 360)
        bad = has_lo & has_hi & (amin > amax)
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            self._fail("branch", r, "ANGMIN", f"ANGMIN = {amin[r]:g} exceeds ANGMAX = "
                       f"{amax[r]:g} degrees")

    def _validate_gencost(self) -> None:
        gc = self.gencost
        if gc.ndim != 2 or gc.shape[0] not in (self.n_gen, 2 * self.n_gen):
            raise CaseDataError(f"mpc.gencost has {gc.shape[0]} rows; expected one per generator "
                                f"({self.n_gen}) or two per generator ({2 * self.n_gen})",
                                path=self.source, field="mpc.gencost")
        if gc.shape[1] < idx.COST:
            raise CaseDataError("mpc.gencost needs at least 5 columns "
                                "(MODEL STARTUP SHUTDOWN NCOST COST...)", path=self.source,
                                field="mpc.gencost")
        for r, row in enumerate(gc):
            model, n = row[idx.MODEL], row[idx.NCOST]
            if model not in (idx.PW_LINEAR, idx.POLYNOMIAL):
                self._fail("gencost", r, "MODEL", f"{model:g} is not a cost model "
                           "(1 = piecewise linear, 2 = polynomial)")
            for col, name in ((idx.STARTUP, "STARTUP"), (idx.SHUTDOWN, "SHUTDOWN")):
                if not np.isfinite(row[col]):
                    self._fail("gencost", r, name, f"{row[col]:g} is not a valid cost: it must "
                               "be finite")
            if not np.isfinite(n) or n != np.floor(n) or n < 1:
                self._fail("gencost", r, "NCOST", f"{n:g} is not a positive integer")
            per = 2 if model == idx.PW_LINEAR else 1
            if n * per > gc.shape[1] - idx.COST:
                self._fail("gencost", r, "NCOST", f"NCOST = {int(n)} needs "
                           f"{idx.COST + per * int(n)} columns, the matrix has {gc.shape[1]}")
            need = idx.COST + per * int(n)
            coeffs = row[idx.COST:need]
            if np.isnan(coeffs).any():
                self._fail("gencost", r, "COST", "NaN cost coefficient")
            if not np.isfinite(coeffs).all():
                k = int(np.flatnonzero(~np.isfinite(coeffs))[0])
                self._fail("gencost", r, "COST", f"cost entry {k + 1} is {coeffs[k]:g}: cost "
                           "coefficients and breakpoints must be finite")
            if model == idx.PW_LINEAR:
                if n < 2:
                    self._fail("gencost", r, "NCOST", "a piecewise-linear cost needs >= 2 points")
                xs = coeffs[0::2]
                if (np.diff(xs) <= 0).any():
                    self._fail("gencost", r, "COST",
                               "piecewise-linear breakpoints x1 < x2 < ... must increase")


@dataclass(frozen=True)
class _Rule:
    """The valid range of one field: finite unless an infinity is allowed (MATPOWER's "no
    limit"), optional bounds, or a list of the only valid values."""

    meaning: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    pos_inf: bool = False
    neg_inf: bool = False
    values: tuple[float, ...] | None = None


# Bus numbers must be integers a double holds exactly (every integer up to 2^53 is one).
MAX_BUS_NUMBER = 2 ** 53
# MATPOWER only asks for baseMVA > 0; outside this range per-unit values lose their precision
# (1e308 MVA turns every load into a subnormal number) or overflow
BASE_MVA_RANGE = (1e-6, 1e9)

_FINITE = _Rule()
_STATUS = _Rule("1 = in service, 0 = out of service", values=(0.0, 1.0))
_RATE = _Rule("a rating; 0 or Inf means no limit", lo=0.0, pos_inf=True)
_RAMP = _Rule("a ramp rate; Inf means no limit", lo=0.0, pos_inf=True)
_UPPER = _Rule(pos_inf=True)
_LOWER = _Rule(neg_inf=True)

#: The range of every field (0-based column -> rule) that :meth:`Case.validate` checks;
#: bus numbers, bus types and element buses are checked separately.
FIELD_RULES: dict[str, dict[int, _Rule]] = {
    "bus": {
        idx.PD: _FINITE, idx.QD: _FINITE, idx.GS: _FINITE, idx.BS: _FINITE,
        idx.BUS_AREA: _FINITE, idx.VA: _FINITE, idx.ZONE: _FINITE,
        idx.VM: _Rule("a voltage magnitude, p.u.", lo=0.0),
        idx.BASE_KV: _Rule("a base voltage, kV", lo=0.0),
        idx.VMAX: _Rule("a voltage limit, p.u.; Inf means no limit", lo=0.0, lo_open=True,
                        pos_inf=True),
        idx.VMIN: _Rule("a voltage limit, p.u.", lo=0.0),
    },
    "gen": {
        idx.PG: _FINITE, idx.QG: _FINITE, idx.MBASE: _FINITE, idx.PC1: _FINITE,
        idx.PC2: _FINITE, idx.APF: _FINITE,
        idx.QMAX: _UPPER, idx.QMIN: _LOWER, idx.PMAX: _UPPER, idx.PMIN: _LOWER,
        idx.QC1MAX: _UPPER, idx.QC2MAX: _UPPER, idx.QC1MIN: _LOWER, idx.QC2MIN: _LOWER,
        idx.VG: _Rule("a voltage set-point, p.u.", lo=0.0),
        idx.GEN_STATUS: _STATUS,
        idx.RAMP_AGC: _RAMP, idx.RAMP_10: _RAMP, idx.RAMP_30: _RAMP, idx.RAMP_Q: _RAMP,
    },
    "branch": {
        idx.BR_R: _FINITE, idx.BR_X: _FINITE, idx.BR_B: _FINITE,
        idx.RATE_A: _RATE, idx.RATE_B: _RATE, idx.RATE_C: _RATE,
        idx.TAP: _Rule("a tap ratio; 0 means none (ratio 1)", lo=0.0),
        idx.SHIFT: _Rule("a phase shift, degrees", lo=-360.0, hi=360.0),
        idx.BR_STATUS: _STATUS,
        # MATPOWER: an angle-difference limit of 0, <= -360 / >= 360 or -Inf / +Inf is none
        idx.ANGMIN: _Rule("an angle-difference limit, degrees; 0, -360 or -Inf means none",
                          hi=360.0, hi_open=True, neg_inf=True),
        idx.ANGMAX: _Rule("an angle-difference limit, degrees; 0, 360 or Inf means none",
                          lo=-360.0, lo_open=True, pos_inf=True),
    },
}


def _as_matrix(data: object, min_cols: int, name: str, case: Case) -> np.ndarray:
    arr = np.array(data, dtype=float, ndmin=2)
    if arr.size == 0 and name == "gen":
        return np.zeros((0, min_cols))
    if arr.ndim != 2 or arr.shape[1] < min_cols:
        raise CaseDataError(f"mpc.{name} needs at least {min_cols} columns, has "
                            f"{arr.shape[1] if arr.ndim == 2 else arr.ndim}",
                            path=case.source, field=f"mpc.{name}")
    return arr


def _pad(arr: np.ndarray, ncols: int) -> np.ndarray:
    if arr.shape[1] >= ncols:
        return arr[:, :ncols].copy()
    out = np.zeros((arr.shape[0], ncols))
    out[:, :arr.shape[1]] = arr
    return out
