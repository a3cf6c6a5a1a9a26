"""Measurement model for state estimation: ``z = h(x) + e`` and its sparse Jacobian.

Channels (any subset, in this order): active and reactive bus injections, active and reactive
flows at the from end and at the to end of branches, and voltage magnitudes. The AC state is
``x = [Va at non-reference buses, Vm at all buses]`` (radians, p.u.); the DC state is the
non-reference angles and ``z = H theta + z0``, with ``H`` a function of the current branch
reactances (D-FACTS move it, which is what moving-target defence exploits).

Formulas are MATPOWER's ``dSbus_dV`` / ``dSbr_dV`` (polar). Everything is in p.u.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from gridopt.network import Admittances, Network
from gridopt.sparse_util import FixedPattern, matvec

CHANNEL_KINDS = ("p_inj", "q_inj", "p_from", "q_from", "p_to", "q_to", "vm")


@dataclass(frozen=True)
class MeasurementSet:
    """Which quantities are measured: bus indices for injections and |V|, in-service branch
    positions for flows (see :meth:`Network.branch_positions`)."""

    p_inj: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    q_inj: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    p_from: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    q_from: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    p_to: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    q_to: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    vm: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        for k in CHANNEL_KINDS:
            object.__setattr__(self, k, np.asarray(getattr(self, k), dtype=np.int64).ravel())

    @classmethod
    def full_ac(cls, net: Network) -> MeasurementSet:
        """Every injection, both-end P/Q flow of every in-service branch, every |V|."""
        b, br = np.arange(net.n_bus), np.arange(net.n_branch)
        return cls(p_inj=b, q_inj=b, p_from=br, q_from=br, p_to=br, q_to=br, vm=b)

    @classmethod
    def dc_default(cls, net: Network) -> MeasurementSet:
        """The DC default: every bus injection and every in-service branch's from-end flow."""
        return cls(p_inj=np.arange(net.n_bus), p_from=np.arange(net.n_branch))

    @property
    def size(self) -> int:
        return sum(getattr(self, k).size for k in CHANNEL_KINDS)

    def labels(self, net: Network) -> list[str]:
        """Human-readable channel names with MATPOWER bus numbers and case branch rows."""
        bus = net.case.bus_numbers
        out = []
        for k in CHANNEL_KINDS:
            for i in getattr(self, k):
                if k in ("p_inj", "q_inj", "vm"):
                    out.append(f"{k}[bus {bus[i]}]")
                else:
                    out.append(f"{k}[branch {net.branch_rows[i] + 1}]")
        return out


class ACMeasurementModel:
    """``h(x)`` and ``dh/dx`` (sparse CSR) for one network and measurement set.

    The Jacobian's pattern and a gather index are built once: every call computes the
    derivative values of the bus injections on the ``Ybus`` pattern and of the branch flows at
    their two ends, and gathers them into the fixed CSR layout. Reactances can be changed with
    :meth:`set_reactance` (D-FACTS), which refills admittance values only.
    """

    def __init__(self, net: Network, channels: MeasurementSet, x: np.ndarray | None = None):
        self.net, self.channels = net, channels
        self.ref = net.bus_types.ref[0]
        self.nonref = np.setdiff1d(np.arange(net.n_bus), [self.ref])
        self.n_state = self.nonref.size + net.n_bus
        self.m = channels.size
        self._build_layout()
        self.set_reactance(x)

    # ------------------------------------------------------------------ layout
    def _build_layout(self) -> None:
        net, c = self.net, self.channels
        nb, nl = net.n_bus, net.n_branch
        nnz = net.ybus_rows.size
        va_col = np.full(nb, -1)
        va_col[self.nonref] = np.arange(self.nonref.size)
        vm_col = self.nonref.size + np.arange(nb)
        # value blocks (offsets into one real vector), see jacobian()
        off = {}
        sizes = [("re_bva", nnz), ("im_bva", nnz), ("re_bvm", nnz), ("im_bvm", nnz)]
        for end in ("f", "t"):
            sizes += [(f"re_{end}va", 2 * nl), (f"im_{end}va", 2 * nl),
                      (f"re_{end}vm", 2 * nl), (f"im_{end}vm", 2 * nl)]
        sizes.append(("one", 1))
        pos = 0
        for name, n in sizes:
            off[name] = pos
            pos += n
        self._n_values = pos
        rows, cols, src = [], [], []
        row0 = 0
        yr, yc = net.ybus_rows, net.ybus_cols
        for kind, part in (("p_inj", "re"), ("q_inj", "im")):
            chans = getattr(c, kind)
            rowmap = np.full(nb, -1)
            rowmap[chans] = np.arange(chans.size)
            keep = rowmap[yr] >= 0
            k = np.flatnonzero(keep)
            r = rowmap[yr[k]] + row0
            va_ok = va_col[yc[k]] >= 0
            rows += [r[va_ok], r]
            cols += [va_col[yc[k]][va_ok], vm_col[yc[k]]]
            src += [off[f"{part}_bva"] + k[va_ok], off[f"{part}_bvm"] + k]
            row0 += chans.size
        for kind, end, part in (("p_from", "f", "re"), ("q_from", "f", "im"),
                                ("p_to", "t", "re"), ("q_to", "t", "im")):
            chans = getattr(c, kind)
            r = np.arange(chans.size) + row0
            for side, bus in ((0, net.f), (1, net.t)):   # derivative w.r.t. the f / t voltage
                entry = side * nl + chans
                b = bus[chans]
                va_ok = va_col[b] >= 0
                rows += [r[va_ok], r]
                cols += [va_col[b][va_ok], vm_col[b]]
                src += [off[f"{part}_{end}va"] + entry[va_ok], off[f"{part}_{end}vm"] + entry]
            row0 += chans.size
        r = np.arange(c.vm.size) + row0
        rows.append(r)
        cols.append(vm_col[c.vm])
        src.append(np.full(c.vm.size, off["one"]))
        rows, cols, src = (np.concatenate(a).astype(np.int64) for a in (rows, cols, src))
        order = np.lexsort((cols, rows))
        self._gather = src[order]
        self._indices = cols[order].astype(np.int32)
        self._indptr = np.r_[0, np.cumsum(np.bincount(rows, minlength=self.m))].astype(np.int32)
        self._off = off

    def set_reactance(self, x: np.ndarray | None) -> None:
        """Use in-service reactances ``x`` (default: the case's) from now on: the entries of
        the branches whose reactance changed are refilled
        (:class:`~gridopt.network.Admittances`)."""
        adm = getattr(self, "_adm", None)
        if adm is None:
            adm = self._adm = Admittances(self.net, x)
            self.ybus, self.yf, self.yt = adm.ybus, adm.yf, adm.yt
            self.yff, self.yft, self.ytf, self.ytt = adm.yff, adm.yft, adm.ytf, adm.ytt
        else:
            adm.set(x)

    # ------------------------------------------------------------------ state <-> voltage
    def state_from_voltage(self, v: np.ndarray) -> np.ndarray:
        return np.r_[np.angle(v)[self.nonref], np.abs(v)]

    def voltage_from_state(self, x: np.ndarray, va_ref: float = 0.0) -> np.ndarray:
        va = np.full(self.net.n_bus, va_ref)
        va[self.nonref] = x[:self.nonref.size]
        return x[self.nonref.size:] * np.exp(1j * va)

    # ------------------------------------------------------------------ model
    def h(self, v: np.ndarray) -> np.ndarray:
        """Measured quantities at complex voltages ``v``, stacked in channel order."""
        c, net = self.channels, self.net
        vf, vt = v[net.f], v[net.t]
        sbus = v * np.conj(matvec(self.ybus, v))
        sf = vf * np.conj(self.yff * vf + self.yft * vt)
        st = vt * np.conj(self.ytf * vf + self.ytt * vt)
        return np.concatenate([sbus.real[c.p_inj], sbus.imag[c.q_inj], sf.real[c.p_from],
                               sf.imag[c.q_from], st.real[c.p_to], st.imag[c.q_to],
                               np.abs(v)[c.vm]])

    def jacobian(self, v: np.ndarray) -> sp.csr_matrix:
        """``dh/dx`` at ``v``: rows in channel order, columns ``[Va non-ref, Vm]``.

        Derivatives are MATPOWER's ``dSbus_dV`` and ``dSbr_dV`` (polar) evaluated entry by
        entry on the fixed pattern.
        """
        net = self.net
        vm = np.abs(v)
        vn = v / vm
        # bus injections on the Ybus pattern
        r, col, y = net.ybus_rows, net.ybus_cols, self.ybus.data
        ibus = self.ybus @ v
        a = v[r] * np.conj(y * v[col])
        bva = -1j * a
        bvm = a / vm[col]
        d = net.ybus_diag
        bva[d] += 1j * v * np.conj(ibus)
        bvm[d] += np.conj(ibus) * vn
        # branch flows: derivatives w.r.t. the from-bus voltage (first nl) and to-bus voltage
        vf, vt, nf, nt = v[net.f], v[net.t], vn[net.f], vn[net.t]
        i_f = self.yff * vf + self.yft * vt
        i_t = self.ytf * vf + self.ytt * vt
        fva = np.r_[1j * (np.conj(i_f) * vf - vf * np.conj(self.yff * vf)),
                    -1j * vf * np.conj(self.yft * vt)]
        fvm = np.r_[vf * np.conj(self.yff * nf) + np.conj(i_f) * nf,
                    vf * np.conj(self.yft * nt)]
        tva = np.r_[-1j * vt * np.conj(self.ytf * vf),
                    1j * (np.conj(i_t) * vt - vt * np.conj(self.ytt * vt))]
        tvm = np.r_[vt * np.conj(self.ytf * nf),
                    vt * np.conj(self.ytt * nt) + np.conj(i_t) * nt]
        vals = np.concatenate([bva.real, bva.imag, bvm.real, bvm.imag,
                               fva.real, fva.imag, fvm.real, fvm.imag,
                               tva.real, tva.imag, tvm.real, tvm.imag, [1.0]])
        return sp.csr_matrix((vals[self._gather], self._indices, self._indptr),
                             shape=(self.m, self.n_state))


class DCMeasurementModel:
    """DC model ``z = H theta + z0`` over non-reference angles; ``H`` is rebuilt from branch
    susceptances through a :class:`FixedPattern`, so a D-FACTS change costs one mat-vec.

    Only active-power channels (``p_inj``, ``p_from``, ``p_to``) exist in the DC model.
    """

    def __init__(self, net: Network, channels: MeasurementSet) -> None:
        if any(getattr(channels, k).size for k in ("q_inj", "q_from", "q_to", "vm")):
            raise ValueError("the DC measurement model has only p_inj, p_from and p_to channels")
        self.net, self.channels = net, channels
        self.ref = net.bus_types.ref[0]
        self.nonref = np.setdiff1d(np.arange(net.n_bus), [self.ref])
        col = np.full(net.n_bus, -1)
        col[self.nonref] = np.arange(self.nonref.size)
        f, t = net.f, net.t
        rows, cols, src, coef = [], [], [], []
        # injection rows: P_i = sum_l A[l,i] * b_l * (theta_f - theta_t)
        start = 0
        inj = channels.p_inj
        pos = np.full(net.n_bus, -1)
        pos[inj] = np.arange(inj.size)
        for ends_sign, bus in ((1.0, f), (-1.0, t)):
            r = pos[bus]
            for sign_col, other in ((1.0, f), (-1.0, t)):
                keep = (r >= 0) & (col[other] >= 0)
                rows.append(r[keep] + start)
                cols.append(col[other][keep])
                src.append(np.flatnonzero(keep))
                coef.append(np.full(keep.sum(), ends_sign * sign_col))
        start += inj.size
        for sign_end, chans in ((1.0, channels.p_from), (-1.0, channels.p_to)):
            r = np.arange(chans.size) + start
            for sign_col, ends in ((1.0, f), (-1.0, t)):
                cc = col[ends[chans]]
                keep = cc >= 0
                rows.append(r[keep])
                cols.append(cc[keep])
                src.append(chans[keep])
                coef.append(np.full(keep.sum(), sign_end * sign_col))
            start += chans.size
        self.m = start
        self.pattern = FixedPattern(np.concatenate(rows), np.concatenate(cols),
                                    np.concatenate(src), np.concatenate(coef),
                                    (self.m, self.nonref.size), net.n_branch)
        # z0 is linear in the branch flows at theta = va_ref e_ref: pf_l = b_l (a_l va_ref -
        # shift_l), a_l = +1 / -1 where the reference is branch l's from / to end; injections
        # are the incidence-weighted sums of those flows (see offset())
        self._a_ref = (f == self.ref).astype(float) - (t == self.ref).astype(float)
        lines = np.arange(net.n_branch)
        inc = sp.csr_matrix((np.r_[np.ones(lines.size), -np.ones(lines.size)],
                             (np.r_[f, t], np.r_[lines, lines])), shape=(net.n_bus, net.n_branch))
        eye = sp.eye(net.n_branch, format="csr")
        self._offset_map = sp.vstack([inc[inj], eye[channels.p_from], -eye[channels.p_to]],
                                     format="csr")

    def H(self, x: np.ndarray | None = None) -> sp.csr_matrix:
        """``dz/dtheta`` for in-service reactances ``x`` (default the case's)."""
        return self.pattern.matrix(self.net.dc_susceptance(x))

    def offset(self, x: np.ndarray | None = None, va_ref: float = 0.0) -> np.ndarray:
        """``z0``: the phase-shifter injections and the reference angle's contribution.

        MATPOWER's ``Bbus theta + Pbusinj`` and ``Bf theta + Pfinj`` at ``theta = va_ref e_ref``,
        computed as one fixed linear map of the branch flows ``b (a_ref va_ref - shift)``
        (no B-matrix is built: a D-FACTS change costs one sparse mat-vec)."""
        b = self.net.dc_susceptance(x)
        return self._offset_map @ (b * (self._a_ref * va_ref - self.net.shift_rad))

    def offset_rebuilt(self, x: np.ndarray | None = None, va_ref: float = 0.0) -> np.ndarray:
        """:meth:`offset` from MATPOWER's B-matrices built anew (the reference it is tested
        against)."""
        net, c = self.net, self.channels
        bbus, bf, pbusinj, pfinj = net.dc_matrices(x)
        th = np.zeros(net.n_bus)
        th[self.ref] = va_ref
        pbus = bbus @ th + pbusinj
        pf = bf @ th + pfinj
        return np.concatenate([pbus[c.p_inj], pf[c.p_from], -pf[c.p_to]])

    def h(self, theta_full: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """``z`` for bus angles ``theta_full`` (all buses, radians)."""
        th = theta_full[self.nonref]
        return self.H(x) @ th + self.offset(x, float(theta_full[self.ref]))
