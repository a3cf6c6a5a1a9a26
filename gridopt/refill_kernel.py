"""The compiled branch refill of :class:`gridopt.network.Admittances` (numba).

One call of :func:`refill` finds the branches whose reactance changed, recomputes their
pi-model admittances with numpy's own complex arithmetic (products ``(ar br - ai bi, ar bi +
ai br)``, Smith's division scaled by ``1 / (c + d r)``), scatters them into the branch arrays,
``Yf`` and ``Yt``, and recomputes the ``Ybus`` entries they reach from their whole rows of the
pattern's map; it returns how many branches changed.

The kernels live at module level, not in a closure: numba's on-disk cache (``cache=True``)
finds a module-level function again in the next process, whereas a closure's entry misses
and is compiled and written anew by every process.
"""

from __future__ import annotations

import numba


@numba.njit(cache=True, nogil=True)
def cdiv(ar, ai, br, bi):  # pragma: no cover - jitted
    abr, abi = abs(br), abs(bi)
    if abr >= abi:
        if abr == 0 and abi == 0:
            return ar / abr, ai / abr
        rat = bi / br
        scl = 1.0 / (br + bi * rat)
        return (ar + ai * rat) * scl, (ai - ar * rat) * scl
    rat = br / bi
    scl = 1.0 / (bi + br * rat)
    return (ar * rat + ai) * scl, (ai * rat - ar) * scl


@numba.njit(cache=True, nogil=True)
def refill(x, x_old, r, bch, tap_re, tap_im, yff, yft, ytf, ytt, values, yf, yt,
           pf, pt, g_ptr, g_pos, m_indptr, m_indices, m_coef, ybus, mark,
           max_changed):  # pragma: no cover - jitted
    nl = x.size
    n = 0
    for j in range(nl):
        if x[j] != x_old[j]:
            n += 1
    if n == 0 or n > max_changed:
        return n
    for j in range(nl):
        if x[j] == x_old[j]:
            continue
        # ys = 1 / (r + 1j x); ytt = ys + 0.5j b; yff = ytt / (tap conj(tap));
        # yft = -ys / conj(tap); ytf = -ys / tap  (Network.branch_admittances)
        ysr, ysi = cdiv(1.0, 0.0, r[j], x[j])
        tr, ti = tap_re[j], tap_im[j]
        tttr, ttti = ysr, ysi + 0.5 * bch[j]
        dr = tr * tr - ti * (-ti)
        di = tr * (-ti) + ti * tr
        ffr, ffi = cdiv(tttr, ttti, dr, di)
        ftr, fti = cdiv(-ysr, -ysi, tr, -ti)
        tfr, tfi = cdiv(-ysr, -ysi, tr, ti)
        yff[j] = complex(ffr, ffi)
        yft[j] = complex(ftr, fti)
        ytf[j] = complex(tfr, tfi)
        ytt[j] = complex(tttr, ttti)
        values[j] = yff[j]
        values[nl + j] = yft[j]
        values[2 * nl + j] = ytf[j]
        values[3 * nl + j] = ytt[j]
        yf[pf[j]] = yff[j]
        yf[pt[j]] = yft[j]
        yt[pf[j]] = ytf[j]
        yt[pt[j]] = ytt[j]
        x_old[j] = x[j]
        for k in range(g_ptr[j], g_ptr[j + 1]):
            p = g_pos[k]
            mark[p] = 1
    for p in range(mark.size):
        if mark[p] == 0:
            continue
        mark[p] = 0
        acc = 0j
        for q in range(m_indptr[p], m_indptr[p + 1]):
            acc += m_coef[q] * values[m_indices[q]]
        ybus[p] = acc
    return n
