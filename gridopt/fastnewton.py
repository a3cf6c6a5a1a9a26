"""The Newton-Raphson iterations of the AC power flow as one numba-compiled loop.

:class:`~gridopt.powerflow.NewtonRaphson` spends most of a small network's solve in Python and
numpy call overhead (about 35 us per iteration on case30, for a few microseconds of
arithmetic). :func:`newton` runs the same iterations — mismatch, Jacobian values on the fixed
pattern, the fixed-pattern LU of :mod:`gridopt.fastlu`, the polar update — without leaving
compiled code. It stops where the Python loop would need SuperLU: a refused pivot, or a step
that does not reduce the mismatch *and* was not solved accurately (the residual of the linear
system, ``max|J dx + f|``, above :data:`STEP_RTOL` times ``max|f|``). An accurate step is taken
even when the mismatch rises, as MATPOWER's ``newtonpf`` and a pivoting LU take it (on
case2869pegase the first step from the case's voltages does: recomputing it with SuperLU gave
the same step and left the rest of the solve in the Python loop). Otherwise it returns the last
accepted iterate with ``NEEDS_PIVOTING`` and the caller finishes with partial pivoting, so
results never depend on the shortcut. A start whose mismatch is not finite returns
``NOT_FINITE`` at once; nothing in the loop raises (a zero voltage magnitude gives a zero
Jacobian column, a refused pivot).
"""

from __future__ import annotations

import numpy as np

from gridopt.fastlu import AVAILABLE

DONE, NEEDS_PIVOTING, NOT_FINITE = 0, 1, 2
# a Newton step is accurate when max|J dx + f| <= STEP_RTOL * max|f|
STEP_RTOL = 1e-6

if AVAILABLE:
    import numba

    from gridopt.fastlu import _factor, _solve

    @numba.njit(cache=True, nogil=True)
    def _mismatch(y_indptr, y_indices, y_data, v, sbus, pvpq, pq, ibus,
                  f):  # pragma: no cover - jitted
        for i in range(v.size):
            acc = 0j
            for p in range(y_indptr[i], y_indptr[i + 1]):
                acc += y_data[p] * v[y_indices[p]]
            ibus[i] = acc
        norm = 0.0
        npvpq = pvpq.size
        for k in range(npvpq):
            i = pvpq[k]
            f[k] = (v[i] * np.conj(ibus[i]) - sbus[i]).real
            norm = max(norm, abs(f[k]))
        for k in range(pq.size):
            i = pq[k]
            f[npvpq + k] = (v[i] * np.conj(ibus[i]) - sbus[i]).imag
            norm = max(norm, abs(f[npvpq + k]))
        for k in range(f.size):
            if not np.isfinite(f[k]):
                return np.nan
        return norm

    @numba.njit(cache=True, nogil=True)
    def newton(y_indptr, y_indices, y_data, y_rows, diag, v, sbus, pvpq, pq, gather, order,
               perm, a_indptr, a_indices, l_indptr, l_indices, l_data, u_indptr, u_indices,
               u_data, work, rtol, tol, max_iter, step_rtol):  # pragma: no cover - jitted
        """Iterate in place on ``v``; returns ``(status, iterations, final mismatch)``."""
        nb, nnz = v.size, y_data.size
        npvpq, n = pvpq.size, pvpq.size + pq.size
        ibus = np.empty(nb, np.complex128)
        f = np.empty(n)
        norm = _mismatch(y_indptr, y_indices, y_data, v, sbus, pvpq, pq, ibus, f)
        if not np.isfinite(norm):
            return NOT_FINITE, 0, norm
        src = np.empty(4 * nnz)
        a = np.empty(order.size)
        b = np.empty(n)
        v_new = np.empty(nb, np.complex128)
        ibus_new = np.empty(nb, np.complex128)
        f_new = np.empty(n)
        res = np.empty(n)
        vm, va = np.abs(v), np.angle(v)
        vm_new, va_new = vm.copy(), va.copy()
        it = 0
        while norm > tol and it < max_iter:
            # Jacobian values on the Ybus pattern: dS/dVa and dS/dVm (MATPOWER's dSbus_dV)
            for k in range(nnz):
                r, c = y_rows[k], y_indices[k]
                s = v[r] * np.conj(y_data[k] * v[c])
                dva = -1j * s
                m = abs(v[c])
                # a zero magnitude (VM = 0 or VG = 0 in the data) makes the Jacobian singular:
                # its pivot is refused below and the caller reports non-convergence
                dvm = s / m if m > 0.0 else 0j
                src[k], src[nnz + k] = dva.real, dvm.real
                src[2 * nnz + k], src[3 * nnz + k] = dva.imag, dvm.imag
            for i in range(nb):
                k = diag[i]
                vi = np.conj(ibus[i])
                dva = 1j * v[i] * vi
                m = abs(v[i])
                dvm = vi * v[i] / m if m > 0.0 else 0j
                src[k] += dva.real
                src[nnz + k] += dvm.real
                src[2 * nnz + k] += dva.imag
                src[3 * nnz + k] += dvm.imag
            for p in range(order.size):
                a[p] = src[gather[order[p]]]
            work[:] = 0.0
            if not _factor(n, a_indptr, a_indices, a, l_indptr, l_indices, l_data, u_indptr,
                           u_indices, u_data, work, rtol):
                return NEEDS_PIVOTING, it, norm
            for p in range(n):
                b[p] = -f[perm[p]]
            _solve(n, l_indptr, l_indices, l_data, u_indptr, u_indices, u_data, b)
            # residual of the permuted system J_p y = -f_p: is the step exact to rounding?
            for p in range(n):
                res[p] = f[perm[p]]
            for j in range(n):
                bj = b[j]
                for p in range(a_indptr[j], a_indptr[j + 1]):
                    res[a_indices[p]] += a[p] * bj
            res_max = 0.0
            for p in range(n):
                res_max = max(res_max, abs(res[p]))
            accurate = res_max <= step_rtol * norm
            vm_new[:] = vm
            va_new[:] = va
            for p in range(n):
                j = perm[p]                      # the Newton step's entry j is b[p]
                if j < npvpq:
                    va_new[pvpq[j]] += b[p]
                else:
                    vm_new[pq[j - npvpq]] += b[p]
            for i in range(nb):
                v_new[i] = vm_new[i] * np.exp(1j * va_new[i])
            norm_new = _mismatch(y_indptr, y_indices, y_data, v_new, sbus, pvpq, pq,
                                 ibus_new, f_new)
            if not np.isfinite(norm_new) or not (norm_new < norm or accurate):
                return NEEDS_PIVOTING, it, norm
            it += 1
            vm[:] = vm_new
            va[:] = va_new
            for i in range(nb):
                v[i] = v_new[i]
                ibus[i] = ibus_new[i]
            for p in range(n):
                f[p] = f_new[p]
            norm = norm_new
        return DONE, it, norm
else:                                                          # pragma: no cover
    newton = None
