"""Sparse matrices with a fixed pattern whose entries are linear in a value vector.

Admittance matrices, DC B-matrices and measurement Jacobians all have this shape: entry
``(r, c)`` is a fixed combination of per-branch (or per-bus) values. :class:`FixedPattern`
computes the CSR pattern and the linear map ``values -> data`` once; afterwards a new matrix for
new values costs one sparse mat-vec, with no pattern work, sorting or duplicate summing.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp

_MATVEC_DTYPES = (np.dtype(np.float64), np.dtype(np.complex128))


@functools.cache
def _matvec_kernels() -> tuple:
    """(csr kernel, csc kernel) of :mod:`gridopt.matvec_kernel`, or () without numba: imported
    on the first product, so that importing the grid core (a one-shot power flow) does not
    import numba."""
    try:
        from gridopt.matvec_kernel import csc_matvec, csr_matvec
    except ImportError:              # pragma: no cover - numba is a dependency
        return ()
    return csr_matvec, csc_matvec


def matvec(a: sp.spmatrix, x: np.ndarray) -> np.ndarray:
    """``a @ x`` for a CSR or CSC matrix and a vector, the same numbers as scipy's to the last
    bit (its kernels' summation order, no fused multiply-add).

    Why: scipy's ``@`` spends several microseconds in Python-level checks and dispatch before
    its C++ kernel runs, more than the arithmetic on the small matrices of a per-step OPF,
    power flow or state estimate (a dozen products per microgrid and step); the compiled loop
    here is called directly. Any other case (another format or dtype, a float matrix with a
    complex vector, a shape mismatch, no numba) is scipy's ``a @ x``, errors included.
    """
    fmt = a.format
    if (type(x) is np.ndarray and x.ndim == 1
            and x.dtype == a.dtype and x.dtype in _MATVEC_DTYPES
            and x.shape[0] == a.shape[1] and fmt in ("csr", "csc")):
        kernels = _matvec_kernels()
        if kernels:
            out = np.zeros(a.shape[0], x.dtype)
            kernels[fmt == "csc"](a.indptr, a.indices, a.data, x, out)
            return out
    return a @ x


class FixedPattern:
    """Entry ``k`` adds ``coef[k] * values[src[k]]`` to position ``(rows[k], cols[k])``.

    ``diagonal=True`` keeps every diagonal position in the pattern even when no entry maps
    there (the power-flow Jacobian code relies on an explicit diagonal).
    """

    def __init__(self, rows: np.ndarray, cols: np.ndarray, src: np.ndarray, coef: np.ndarray,
                 shape: tuple[int, int], n_values: int, *, diagonal: bool = False) -> None:
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        pr, pc = rows, cols
        if diagonal:
            d = np.arange(min(shape))
            pr, pc = np.r_[rows, d], np.r_[cols, d]
        keys = np.unique(pr * shape[1] + pc)
        self.shape = shape
        self.rows, self.cols = keys // shape[1], keys % shape[1]
        self.indices = self.cols.astype(np.int32)
        self.indptr = np.r_[0, np.cumsum(np.bincount(self.rows, minlength=shape[0]))].astype(
            np.int32)
        pos = np.searchsorted(keys, rows * shape[1] + cols)
        self.map = sp.csr_matrix((np.asarray(coef, float), (pos, np.asarray(src, np.int64))),
                                 shape=(keys.size, n_values))
        self.nnz = keys.size

    def position(self, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Data-array positions of entries ``(r, c)`` (which must be in the pattern)."""
        keys = self.rows * self.shape[1] + self.cols
        return np.searchsorted(keys, np.asarray(r) * self.shape[1] + np.asarray(c))

    def data(self, values: np.ndarray) -> np.ndarray:
        """The CSR value array for ``values``."""
        return matvec(self.map, values)

    def matrix(self, values: np.ndarray, out: sp.csr_matrix | None = None) -> sp.csr_matrix:
        """The CSR matrix for ``values`` (shares the pattern arrays, owns its data).

        With ``out`` (a matrix this pattern made before, with the same dtype) its value array
        is overwritten in place and ``out`` returned: no new matrix object, which matters in
        hot loops where scipy's constructor checks cost more than the arithmetic.
        """
        data = matvec(self.map, values)
        if out is not None and out.data.shape == data.shape and out.data.dtype == data.dtype:
            out.data[:] = data
            return out
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


class PartialRefill:
    """Where a :class:`FixedPattern`'s value array moves when only some values change: the
    layout :func:`branch_refill_kernel` reads.

    ``groups[g]`` lists the value indices that change together (a branch's four admittances,
    say); the data positions group ``g`` reaches are ``_g_pos[_g_ptr[g]:_g_ptr[g + 1]]``, and
    each is recomputed from its whole row of the pattern's map (``indptr``, ``indices``,
    ``coef``), so that it equals :meth:`FixedPattern.data` there.
    """

    def __init__(self, pattern: FixedPattern, groups: list[np.ndarray] | np.ndarray) -> None:
        m = pattern.map.tocsc()
        m.sort_indices()
        self.indptr = np.asarray(pattern.map.indptr, np.int64)
        self.indices = np.asarray(pattern.map.indices, np.int64)
        self.coef = np.asarray(pattern.map.data, float)
        groups = [np.atleast_1d(np.asarray(g, np.int64)) for g in groups]
        # the data positions of every group: rows of the map with an entry in its columns
        reach = []
        for g in groups:
            pos = np.concatenate([m.indices[m.indptr[c]:m.indptr[c + 1]] for c in g]) \
                if g.size else np.zeros(0, np.int64)
            reach.append(np.unique(pos).astype(np.int64))
        self._g_ptr = np.r_[0, np.cumsum([r.size for r in reach])].astype(np.int64)
        self._g_pos = np.concatenate(reach) if reach else np.zeros(0, np.int64)


@functools.cache
def branch_refill_kernel():
    """The compiled refill of :class:`gridopt.network.Admittances` (numba), or None without
    numba: :func:`gridopt.refill_kernel.refill`, imported on first use so that importing
    the grid core does not import numba."""
    try:
        from gridopt.refill_kernel import refill
    except ImportError:                      # pragma: no cover - numba is a dependency
        return None
    return refill
