"""Weighted-least-squares state estimation and the bad-data tests built on its residual.

* :class:`DCStateEstimator` — linear WLS ``theta = (H'WH)^-1 H'W (z - z0)``. The gain matrix is
  factorised once per ``H`` and the estimator matrix kept, so while the D-FACTS set-points do
  not change an estimate is two dense mat-vecs.
* :class:`ACStateEstimator` — Gauss-Newton on ``h(x)`` with the sparse Jacobian; the gain
  matrix ``H'WH`` is formed on a pattern fixed once (explicit zeros kept, so a flat start does
  not change it) and factorised by :class:`gridopt.fastlu.FixedPatternLU` (SuperLU fallback).
* :func:`chi2_test` — ``J = r'Wr`` against ``chi2.ppf(1 - alpha, m - n)``;
  :meth:`~DCStateEstimator.normalized_residuals` and :func:`largest_normalized_residual` —
  ``|r_i| / sqrt(Omega_ii)`` with ``Omega = R - H G^-1 H'``, naming the suspect channel; the
  test of their maximum over the ``m`` tested channels at false-alarm rate ``alpha`` uses the
  Bonferroni threshold :func:`lnr_threshold` (``3.0`` per channel would flag 82 % of clean
  AC case118 scans, ``m = 726``).

A singular gain matrix raises :class:`UnobservableError` naming the buses whose state the
measurements do not determine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack
from scipy.stats import chi2, norm

from detection.errors import UnobservableError
from detection.meter import Meter
from gridopt import idx
from gridopt.fastlu import AVAILABLE as FAST_LU
from gridopt.fastlu import FixedPatternLU
from gridopt.sparse_util import matvec


@dataclass
class Estimate:
    """A WLS estimate: the state, the residual ``z - h(x_hat)`` and ``J = r'Wr``."""

    state: np.ndarray
    residual: np.ndarray
    J: float
    dof: int
    converged: bool = True
    iterations: int = 1
    voltage: np.ndarray | None = None      # AC: complex bus voltages
    theta: np.ndarray | None = None        # DC: all bus angles (radians)


def chi2_threshold(dof: int, alpha: float) -> float:
    """The chi-squared bad-data threshold ``chi2.ppf(1 - alpha, dof)``."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if dof <= 0:
        raise ValueError(f"no redundancy: m - n = {dof}; the chi-squared test needs m > n")
    return float(chi2.ppf(1.0 - alpha, dof))


def chi2_test(estimate: Estimate, alpha: float = 0.01) -> tuple[bool, float]:
    """``(flag, threshold)``: flag is ``J > chi2.ppf(1 - alpha, m - n)``."""
    thr = chi2_threshold(estimate.dof, alpha)
    return bool(thr < estimate.J), thr


def _unobservable(meter: Meter, Hw: np.ndarray, n_state_cols: np.ndarray) -> UnobservableError:
    """Name the buses in the null space of the weighted Jacobian; if it has none (full rank,
    but the factorisation failed), say that the gain matrix is numerically singular."""
    try:
        _, s, vt = np.linalg.svd(Hw, full_matrices=True)
    except np.linalg.LinAlgError:
        s = vt = None
    if s is None or not np.all(np.isfinite(Hw)):
        return UnobservableError("the measurement Jacobian cannot be analysed (its entries "
                                 "overflow or are not finite): the reactances or measurement "
                                 "weights are out of range", buses=[])
    tol = max(Hw.shape) * np.finfo(float).eps * (s[0] if s.size else 1.0)
    rank = int(np.sum(s > tol))
    with np.errstate(over="ignore"):
        gain_overflows = s.size > 0 and not np.isfinite(s[0] ** 2)
    if gain_overflows:
        return UnobservableError("the gain matrix overflows: the measurement weights 1/sigma^2 "
                                 "are too large (a tiny sigma)", buses=[])
    if rank == Hw.shape[1]:
        cond = float(s[0] / s[-1]) if s.size and s[-1] > 0 else float("inf")
        return UnobservableError(
            f"the gain matrix is numerically singular (condition number of the weighted "
            f"Jacobian {cond:.1e}): reactances or measurement weights that span too many "
            "orders of magnitude (a D-FACTS change near -1, a tiny sigma)", buses=[])
    null = vt[rank:]
    involved = np.flatnonzero(np.abs(null).max(axis=0) > 1e-8) if null.size else np.zeros(0, int)
    buses_idx = n_state_cols[involved]          # state column -> bus index
    numbers = sorted({int(b) for b in meter.net.case.bus_numbers[np.unique(buses_idx)]})
    shown = ", ".join(str(b) for b in numbers[:20]) + (" ..." if len(numbers) > 20 else "")
    return UnobservableError(
        f"unobservable measurement set: the gain matrix has rank {rank} of {Hw.shape[1]}; "
        f"the states of buses {shown} are not determined by the {Hw.shape[0]} measurements",
        buses=numbers)


def _cho_solve(factor: tuple[np.ndarray, bool], b: np.ndarray,
               check_finite: bool = False) -> np.ndarray:
    """``cho_solve(factor, b, check_finite=False)`` through LAPACK's potrs directly (the same
    call, without the wrapper's checks: a real share of a small solve)."""
    x, info = lapack.dpotrs(factor[0], b, lower=int(factor[1]))
    if info != 0:                                    # pragma: no cover - an illegal argument
        raise ValueError(f"potrs: illegal value in argument {-info}")
    return x


class DCStateEstimator:
    """Linear WLS on the DC model; refactorises only when the reactances change.

    The gain matrix ``G = H'WH`` is factorised on its fixed sparsity pattern
    (:class:`gridopt.fastlu.FixedPatternLU`, symbolic work done once: an LU without pivoting,
    which for a symmetric positive definite ``G`` is its ``LDL'``), a few microseconds where the
    dense Cholesky of case118's 117 x 117 gain took ~100 us with its scatter; a pivot that
    is not clearly positive (an unobservable or numerically singular configuration) takes the
    dense Cholesky path, which raises :class:`UnobservableError` as before. The dense factor is
    also built, on demand, for the estimator matrix ``K`` and the residual covariance.
    ``sparse_gain = False`` (class or instance attribute) uses the dense Cholesky throughout
    (the reference path).
    """

    sparse_gain = True

    def __init__(self, meter: Meter, x: np.ndarray | None = None) -> None:
        if meter.kind != "dc":
            raise ValueError("DCStateEstimator needs a DC meter")
        self.meter = meter
        self.w = 1.0 / meter.sigma
        self.w2 = self.w ** 2
        self.dof = meter.m - meter.n
        self._x_key: bytes | None = None
        self.factorizations = 0
        self.va_ref = float(np.deg2rad(meter.net.case.bus[meter.model.ref, idx.VA]))
        self.set_reactance(x)

    def set_reactance(self, x: np.ndarray | None) -> None:
        """Use reactances ``x`` (the defender's current D-FACTS configuration).

        Factorises the gain matrix ``H'WH`` (formed sparse; see the class docstring); the
        estimator matrix ``K = G^-1 H'W`` is built on the second estimate with the same ``H``
        and then reused, so a configuration used once costs one factorisation and one solve.
        """
        key = b"" if x is None else np.asarray(x, float).tobytes()
        if key == self._x_key:
            return
        model = self.meter.model
        first = self._x_key is None
        data = model.pattern.data(self.meter.net.dc_susceptance(x))
        if first:
            Hs = model.pattern.matrix(self.meter.net.dc_susceptance(x))
            self.Hs = Hs
            self._HsT = Hs.T                 # a CSC view on the same arrays
            self._gain = _GainPattern(Hs, self.meter.n, self.w2)
            g = self._gain
            self._g_rows = np.repeat(np.arange(g.n), np.diff(g.indptr))  # CSC: col-major
            self._g_diag = np.flatnonzero(g.indices == self._g_rows)
            self._lu = FixedPatternLU(g.indptr, g.indices, g.n) if FAST_LU else None
            self._lu_diag = self._lu.u_indptr[1:] - 1 if self._lu is not None else None
            self._gvals: np.ndarray | None = None
            shifts = np.any(self.meter.net.shift_rad != 0)
            self._z0_zero = (not shifts) and self.va_ref == 0.0
        gvals = self._gain.values(data)
        g_max = np.abs(gvals[self._g_diag]).max()
        factor = None
        sparse = False
        lu = self._lu
        if self.sparse_gain and lu is not None:
            if lu.factor(gvals):
                sparse = bool(np.all(lu.u_data[self._lu_diag] > 1e-20 * g_max))
            if not sparse and self._gvals is not None:
                lu.factor(self._gvals)        # the current configuration's factor again
        if not sparse:
            factor = self._dense_factor(gvals, g_max)
            if factor is None:
                # nothing of the previous configuration has been touched: still consistent
                H_bad = sp.csr_matrix((data, self.Hs.indices, self.Hs.indptr),
                                      shape=self.Hs.shape)
                raise _unobservable(self.meter, H_bad.toarray() * self.w[:, None],
                                    model.nonref)
        self.meter.set_reactance(x)
        self.Hs.data[:] = data                   # refilled in place (the CSC view follows)
        self._H_dense: np.ndarray | None = None
        self.K: np.ndarray | None = None
        self._uses = 0
        self._factor = factor
        self._sparse = sparse
        self._gvals = gvals
        self.z0 = np.zeros(self.meter.m) if self._z0_zero else model.offset(x, self.va_ref)
        self._omega: np.ndarray | None = None
        self._x_key = key
        self.factorizations += 1

    def _dense_factor(self, gvals: np.ndarray, g_max: float) -> tuple[np.ndarray, bool] | None:
        """The dense Cholesky of the gain with values ``gvals``, None if it is not positive
        definite by a clear margin (diagonal of the factor above ``1e-10 sqrt(max G_ii)``)."""
        n = self.meter.n
        G = np.zeros((n, n))
        G[self._gain.indices, self._g_rows] = gvals        # (row, col) of the CSC entries
        # LAPACK's potrf directly: what cho_factor(G, check_finite=False) computes, without
        # its wrapper's checks (a real share of a small factorisation)
        c, info = lapack.dpotrf(G, lower=0, clean=0)
        ok = info == 0 and bool(np.all(np.abs(np.diag(c)) > 1e-10 * np.sqrt(g_max)))
        return (c, False) if ok else None

    def _dense(self) -> tuple[np.ndarray, bool]:
        """The dense Cholesky factor of the current gain (built on first need)."""
        if self._factor is None:
            self._factor = self._dense_factor(self._gvals, np.abs(
                self._gvals[self._g_diag]).max())
            if self._factor is None:             # pragma: no cover - the LU accepted it
                raise UnobservableError("the gain matrix is numerically singular", buses=[])
        return self._factor

    def _gain_solve(self, b: np.ndarray) -> np.ndarray:
        """``G^-1 b`` for one right-hand side: the sparse factor, else the dense one."""
        if self._sparse:
            return self._lu.solve(b)
        return _cho_solve(self._factor, b, check_finite=False)

    def __setstate__(self, state: dict) -> None:
        # _HsT is a view on Hs's arrays (set_reactance refills Hs in place); a copy must get
        # a view on its own Hs, not a copy of the original's transpose
        self.__dict__.update(state)
        if getattr(self, "Hs", None) is not None:
            self._HsT = self.Hs.T

    def reset_cache(self) -> None:
        """Forget the estimator matrix (so that the first estimate of an episode takes the
        same path whatever ran before: bit-for-bit reproducible episodes)."""
        self.K = None
        self._uses = 0

    @property
    def H(self) -> np.ndarray:
        """The current ``H`` as a dense array (m x n)."""
        if self._H_dense is None:
            self._H_dense = self.Hs.toarray()
        return self._H_dense

    def estimate(self, z: np.ndarray) -> Estimate:
        """Estimate the non-reference angles from ``z`` (validated first)."""
        z = self.meter.validate(z)
        zc = z - self.z0
        self._uses += 1
        if self.K is None and self._uses >= 2:
            self.K = _cho_solve(self._dense(), self.H.T * self.w2, check_finite=False)
        if self.K is not None:
            state = self.K @ zc
        else:
            state = self._gain_solve(matvec(self._HsT, self.w2 * zc))
        r = zc - matvec(self.Hs, state)
        theta = np.full(self.meter.net.n_bus, self.va_ref)
        theta[self.meter.model.nonref] = state
        return Estimate(state=state, residual=r, J=float(np.sum((r * self.w) ** 2)),
                        dof=self.dof, theta=theta)

    def residual_rise(self, c: np.ndarray) -> float:
        """``lambda = ||W^1/2 (I - H K) c||^2``: what a measurement change ``c`` adds to the
        noise-free residual, the non-centrality of ``J`` under the attack (exact: the
        estimator is linear)."""
        c = np.asarray(c, float)
        state = self._gain_solve(matvec(self._HsT, self.w2 * c))
        r = (c - matvec(self.Hs, state)) * self.w
        return float(r @ r)

    def omega_diag(self) -> np.ndarray:
        """Diagonal of the residual covariance ``Omega = R - H G^-1 H'``."""
        if self._omega is None:
            hg = _cho_solve(self._dense(), self.H.T, check_finite=False)     # n x m
            self._omega = self.meter.variances - np.einsum("ij,ji->i", self.H, hg)
        return self._omega

    def normalized_residuals(self, estimate: Estimate) -> np.ndarray:
        """``|r_i| / sqrt(Omega_ii)``; NaN for critical channels (``Omega_ii ~ 0``)."""
        return _normalized(estimate.residual, self.omega_diag(), self.meter.variances)


def _normalized(r: np.ndarray, omega: np.ndarray, var: np.ndarray) -> np.ndarray:
    critical = omega <= 1e-10 * var
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.abs(r) / np.sqrt(np.where(critical, np.nan, omega))
    return out


def lnr_threshold(m: int, alpha: float = 0.01) -> float:
    """The largest-normalised-residual test's threshold for ``m`` tested channels at false-alarm
    rate ``alpha``: ``norm.isf(alpha / (2 m))`` (two-sided Bonferroni).

    Each normalised residual of clean Gaussian data is N(0, 1), so one channel exceeds ``t``
    in magnitude with probability ``2 Q(t)``, and the maximum over ``m`` exceeds it with
    probability at most ``2 m Q(t)`` (the union bound; equality as the residuals' correlations
    vanish, below it otherwise). A fixed ``3.0`` is a per-channel test: over ``m = 726``
    channels its false-alarm rate is ``1 - (1 - 0.0027)^726 ~ 0.86``."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if m < 1:
        raise ValueError(f"the test needs at least one non-critical channel, got m = {m}")
    return float(norm.isf(alpha / (2.0 * m)))


def largest_normalized_residual(estimator: DCStateEstimator | ACStateEstimator,
                                estimate: Estimate, threshold: float | None = None,
                                alpha: float = 0.01) -> dict:
    """The largest-normalised-residual test: the suspect channel and whether its normalised
    residual exceeds ``threshold``; by default :func:`lnr_threshold` of the non-critical
    channels at false-alarm rate ``alpha`` (a given ``threshold`` is used as it is, e.g. the
    classical per-channel ``3.0``). Critical channels (``Omega_ii ~ 0``) are not tested."""
    rn = estimator.normalized_residuals(estimate)
    if np.all(np.isnan(rn)):
        raise UnobservableError("every measurement is critical: no redundancy to test",
                                buses=[])
    tested = int(np.sum(~np.isnan(rn)))
    thr = lnr_threshold(tested, alpha) if threshold is None else float(threshold)
    k = int(np.nanargmax(rn))
    return {"flag": bool(rn[k] > thr), "index": k,
            "channel": estimator.meter.labels[k], "value": float(rn[k]),
            "threshold": thr, "alpha": alpha if threshold is None else None,
            "tested_channels": tested, "critical_channels": int(np.sum(np.isnan(rn)))}


class _GainPattern:
    """``G = H' W H`` on a fixed pattern: every product ``H[p,i] w_p H[p,j]`` of one row's
    entries is summed into a precomputed position of G's CSC data. The weights ``w2`` are an
    estimator's, fixed for its life: they are gathered per product once, here."""

    def __init__(self, H: sp.csr_matrix, n: int, w2: np.ndarray) -> None:
        pa, pb, prow = [], [], []
        for p in range(H.shape[0]):
            lo, hi = H.indptr[p], H.indptr[p + 1]
            k = np.arange(lo, hi)
            a, b = np.meshgrid(k, k, indexing="ij")
            pa.append(a.ravel())
            pb.append(b.ravel())
            prow.append(np.full(a.size, p))
        pa, pb, prow = np.concatenate(pa), np.concatenate(pb), np.concatenate(prow)
        gr, gc = H.indices[pa], H.indices[pb]
        keys = gc.astype(np.int64) * n + gr                 # CSC order: column-major
        uniq, self.target = np.unique(keys, return_inverse=True)
        self.indices = (uniq % n).astype(np.int64)
        self.indptr = np.r_[0, np.cumsum(np.bincount(uniq // n, minlength=n))].astype(np.int64)
        self.pa, self.pb, self.n, self.nnz = pa, pb, n, uniq.size
        self._w2_prod = np.asarray(w2, float)[prow]

    def values(self, hdata: np.ndarray) -> np.ndarray:
        """G's CSC data for H's data ``hdata`` (every D-FACTS step or Newton iteration)."""
        return np.bincount(self.target, weights=hdata[self.pa] * hdata[self.pb] * self._w2_prod,
                           minlength=self.nnz)

    def matrix(self, vals: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((vals, self.indices, self.indptr), shape=(self.n, self.n))


class ACStateEstimator:
    """Gauss-Newton WLS on the AC measurement model.

    ``tol`` bounds the largest state update (radians / p.u.) at convergence; the estimate
    starts flat (``|V| = 1``, angles at the reference) unless ``x0`` is given.
    """

    def __init__(self, meter: Meter, *, tol: float = 1e-7, max_iter: int = 20) -> None:
        if meter.kind != "ac":
            raise ValueError("ACStateEstimator needs an AC meter")
        self.meter, self.tol, self.max_iter = meter, tol, max_iter
        self.model = meter.model
        self.w2 = 1.0 / meter.variances
        self.dof = meter.m - meter.n
        self.va_ref = float(np.deg2rad(meter.net.case.bus[self.model.ref, idx.VA]))
        v = np.ones(meter.net.n_bus, complex)
        H = self.model.jacobian(v)
        self._gain = _GainPattern(H, meter.n, self.w2)
        self._lu = FixedPatternLU(self._gain.indptr, self._gain.indices, meter.n) \
            if FAST_LU else None
        self._last_v: np.ndarray | None = None
        self.fallbacks = 0

    def set_reactance(self, x: np.ndarray | None) -> None:
        self.meter.set_reactance(x)

    def flat_start(self) -> np.ndarray:
        v = np.full(self.meter.net.n_bus, np.exp(1j * self.va_ref))
        return self.model.state_from_voltage(v)

    def _solve(self, gvals: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        if self._lu is not None and self._lu.factor(gvals):
            return self._lu.solve(rhs)
        self.fallbacks += 1
        return spla.splu(self._gain.matrix(gvals)).solve(rhs)

    def estimate(self, z: np.ndarray, x0: np.ndarray | None = None) -> Estimate:
        """Estimate ``[Va non-ref, Vm]`` from ``z``; non-convergence is reported, not raised."""
        z = self.meter.validate(z)
        state = self.flat_start() if x0 is None else np.asarray(x0, float).copy()
        converged, iterations = False, 0
        for iterations in range(1, self.max_iter + 1):  # noqa: B007 (reported below)
            v = self.model.voltage_from_state(state, self.va_ref)
            H = self.model.jacobian(v)
            r = z - self.model.h(v)
            gvals = self._gain.values(H.data)
            rhs = H.T @ (self.w2 * r)
            try:
                dx = self._solve(gvals, rhs)
            except RuntimeError:              # SuperLU: exactly singular
                dx = None
            if dx is None or not np.all(np.isfinite(dx)):
                Hw = H.toarray() * np.sqrt(self.w2)[:, None]
                if np.linalg.matrix_rank(Hw) < self.meter.n:
                    cols = np.r_[self.model.nonref, np.arange(self.meter.net.n_bus)]
                    raise _unobservable(self.meter, Hw, cols)
                break
            state = state + dx
            if np.max(np.abs(dx)) < self.tol:
                converged = True
                break
        v = self.model.voltage_from_state(state, self.va_ref)
        r = z - self.model.h(v)
        self._last_v = v
        return Estimate(state=state, residual=r, J=float(np.sum(r * r * self.w2)),
                        dof=self.dof, converged=converged, iterations=iterations, voltage=v)

    def normalized_residuals(self, estimate: Estimate) -> np.ndarray:
        """``|r_i| / sqrt(Omega_ii)`` at the last estimate's linearisation point."""
        v = estimate.voltage if estimate.voltage is not None else self._last_v
        if v is None:
            raise ValueError("call estimate() first")
        Hs = self.model.jacobian(v)
        G = self._gain.matrix(self._gain.values(Hs.data))
        H = Hs.toarray()
        factor = sla.cho_factor(G.toarray(), check_finite=False)
        hg = sla.cho_solve(factor, H.T, check_finite=False)
        omega = self.meter.variances - np.einsum("ij,ji->i", H, hg)
        return _normalized(estimate.residual, omega, self.meter.variances)
