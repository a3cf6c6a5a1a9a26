"""The compiled sparse matrix-vector products of :func:`gridopt.sparse_util.matvec` (numba).

scipy's CSR and CSC kernels term for term (the same summation order, so the same numbers to
the last bit), without scipy's Python-level dispatch. A module of its own, imported on the
first product, so that importing the grid core does not import numba; module-level functions,
so that numba's on-disk cache finds them again in the next process.
"""

from __future__ import annotations

import numba


@numba.njit(cache=True, nogil=True)
def csr_matvec(indptr, indices, data, x, out):  # pragma: no cover - jitted
    # scipy's csr_matvec, term for term: out[i] = sum over the row in storage order
    for i in range(out.size):
        acc = out[i]
        for k in range(indptr[i], indptr[i + 1]):
            acc += data[k] * x[indices[k]]
        out[i] = acc


@numba.njit(cache=True, nogil=True)
def csc_matvec(indptr, indices, data, x, out):  # pragma: no cover - jitted
    # scipy's csc_matvec, term for term: column by column, scattered in storage order
    for j in range(indptr.size - 1):
        xj = x[j]
        for k in range(indptr[j], indptr[j + 1]):
            out[indices[k]] += data[k] * xj
