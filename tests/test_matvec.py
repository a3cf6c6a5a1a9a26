"""The compiled sparse mat-vec (``gridopt.sparse_util.matvec``) against scipy's ``@``: the same
numbers to the last bit on every format and dtype it takes, scipy's own path (and errors)
everywhere else."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from gridopt.sparse_util import matvec


def _matrix(fmt: str, dtype: type, seed: int = 0) -> sp.spmatrix:
    rng = np.random.default_rng(seed)
    a = sp.random(70, 40, density=0.08, format="coo", random_state=seed)
    if dtype is complex:
        a = a.astype(complex) + 1j * sp.random(70, 40, density=0.08, format="coo",
                                               random_state=seed + 1)
    a = a.asformat(fmt)
    a.data *= rng.lognormal(0.0, 4.0, a.data.size)    # magnitudes over many decades
    return a


@pytest.mark.parametrize("fmt", ["csr", "csc"])
@pytest.mark.parametrize("dtype", [float, complex])
def test_matvec_equals_scipy_to_the_last_bit(fmt, dtype):
    rng = np.random.default_rng(1)
    for seed in range(5):
        a = _matrix(fmt, dtype, seed)
        x = rng.normal(size=a.shape[1]) * rng.lognormal(0.0, 3.0, a.shape[1])
        if dtype is complex:
            x = x + 1j * rng.normal(size=a.shape[1])
        np.testing.assert_array_equal(matvec(a, x), a @ x)


def test_matvec_transposed_view_and_unsorted_indices():
    """A CSR matrix's transpose (a CSC view on the same arrays) and indices out of order, as
    scipy keeps them: still scipy's numbers."""
    a = _matrix("csr", float)
    x = np.random.default_rng(2).normal(size=a.shape[0])
    np.testing.assert_array_equal(matvec(a.T, x), a.T @ x)
    b = _matrix("csr", float)
    for i in range(b.shape[0]):                       # reverse every row's storage order
        s = slice(b.indptr[i], b.indptr[i + 1])
        b.indices[s], b.data[s] = b.indices[s][::-1].copy(), b.data[s][::-1].copy()
    b.has_sorted_indices = False
    y = np.random.default_rng(3).normal(size=b.shape[1])
    np.testing.assert_array_equal(matvec(b, y), b @ y)


def test_matvec_leaves_everything_else_to_scipy():
    a = _matrix("csr", float)
    z = np.random.default_rng(4).normal(size=a.shape[1]) * (1 + 1j)
    np.testing.assert_array_equal(matvec(a, z), a @ z)              # mixed dtypes
    np.testing.assert_array_equal(matvec(a.tocoo(), z.real), a.tocoo() @ z.real)
    xm = np.ones((a.shape[1], 2))
    np.testing.assert_array_equal(matvec(a, xm), a @ xm)           # a matrix
    with pytest.raises(ValueError):
        matvec(a, np.ones(a.shape[1] + 1))                          # scipy's shape error
