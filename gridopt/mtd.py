"""Moving-target-defence design on the DC measurement model: meter accuracy and D-FACTS placement.

* :func:`reading_sigma` — per-channel measurement standard deviations of meters accurate to a
  fraction of their nominal reading (an IEC accuracy class), with a floor for channels that
  read (almost) nothing.
* :func:`injection_response` — the angle change ``a`` and the measurement change ``c = H a``
  that make a DC state estimator see a given change of the bus injections (the reference bus
  absorbs the balance). This is what a stealthy attacker injects to fake an injection pattern,
  and what the placement below protects against.
* :func:`line_exposure` and :func:`place_dfacts` — where D-FACTS devices expose such attacks
  best. A reactance change ``x_l -> x_l (1 + d_l)`` moves the defender's Jacobian by
  ``dH = sum_l db_l g_l e_l'`` (``g_l`` the line's pattern in measurement space), and an attack
  ``c = H a`` built on the old Jacobian leaves the residual
  ``r = -(I - P_H') W^1/2 dH a``. To first order in ``dH`` (and exactly in expectation over
  independent random signs ``d_l = +-d``), the residual rise is additive over lines:

      E[lambda] ~= sum_l E[db_l^2] (a_f - a_t)^2 ||(I - P_H) W^1/2 g_l||^2,

  so each line's *exposure* — its term divided by the attack energy ``||W^1/2 c||^2``, the
  expected ``sin^2`` of the angle between the attack and the perturbed column space that line
  contributes — is computed once. :func:`place_dfacts` then chooses the lines that maximise the
  smallest summed exposure over the attack directions (greedy), i.e. the smallest principal
  angle between the attacker's directions and the perturbed column space, as the MTD
  literature chooses D-FACTS placements (Lakshminarayana & Yau 2021, "Cost-benefit analysis
  of moving-target defense in power grids"; Liu & Wu 2020, "Optimal D-FACTS placement in
  moving target defense against false data injection attacks").
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla

from gridopt.measurement import ACMeasurementModel, DCMeasurementModel, MeasurementSet
from gridopt.network import Network
from gridopt.powerflow import run_ac_pf
from gridopt.sparse_util import matvec


def reading_sigma(net: Network, channels: MeasurementSet, accuracy: float,
                  floor: float, v: np.ndarray | None = None) -> np.ndarray:
    """``max(accuracy * |nominal reading|, floor)`` per channel (p.u.).

    The nominal reading is the channel's value at the AC power-flow solution of the case
    (its own loads and dispatch) unless complex voltages ``v`` are given.
    """
    if not (accuracy >= 0 and np.isfinite(accuracy)):
        raise ValueError(f"accuracy must be a finite fraction >= 0, got {accuracy}")
    if not (floor > 0 and np.isfinite(floor)):
        raise ValueError(f"floor must be positive and finite, got {floor}")
    if v is None:
        pf = run_ac_pf(net)
        if not pf.converged:
            raise ValueError("the case's AC power flow does not converge: pass v")
        v = pf.v
    z = ACMeasurementModel(net, channels).h(np.asarray(v, complex))
    return np.maximum(accuracy * np.abs(z), floor)


class InjectionResponse:
    """``a = B_red(x)^-1 dp`` and ``c = H(x) a`` for the DC model of ``net`` (cached per ``x``).

    ``dp`` is a change of the bus injections (p.u., every bus; the reference bus's entry is
    ignored: it takes the balance). ``c`` is the DC-consistent change of every channel of
    ``model``: a state estimator built on ``H(x)`` sees exactly the injection change ``dp``
    and the residual does not move.
    """

    def __init__(self, model: DCMeasurementModel) -> None:
        self.model = model
        self.net = model.net
        self._key: bytes | None = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()       # SuperLU factors do not pickle: refactor on use
        state.pop("_lu", None)
        state.pop("_H", None)
        state["_key"] = None
        return state

    def _factor(self, x: np.ndarray | None) -> None:
        key = b"" if x is None else np.asarray(x, float).tobytes()
        if key == self._key:
            return
        bbus = self.net.dc_matrices(x)[0].tocsc()
        nr = self.model.nonref
        self._lu = spla.splu(bbus[nr][:, nr].tocsc())
        self._H = self.model.H(x)
        self._key = key

    def angles(self, dp: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """Non-reference angle changes (radians) that produce the injection change ``dp``."""
        self._factor(x)
        return self._lu.solve(np.asarray(dp, float)[self.model.nonref])

    def vector(self, dp: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """The measurement change ``c = H(x) a`` (channel order of the model)."""
        a = self.angles(dp, x)
        return np.asarray(matvec(self._H, a)).ravel()


def dfacts_candidates(net: Network) -> np.ndarray:
    """In-service branch positions that can carry a D-FACTS device: lines, not transformers
    (no off-nominal tap or phase shift)."""
    return np.flatnonzero((np.abs(net.tap_ratio - 1.0) < 1e-12) & (net.shift_rad == 0))


def line_exposure(net: Network, channels: MeasurementSet, sigma: np.ndarray,
                  injections: np.ndarray, dx: float = 0.2) -> np.ndarray:
    """Per in-service branch and injection pattern: the expected fraction of the attack's
    energy a random ``+-dx`` reactance change on that line exposes to the residual test.

    ``injections`` is ``(n_patterns, n_bus)``: bus-injection changes (p.u.) the attacker
    fakes. Returns ``(n_branch, n_patterns)``; rows of transformers are zero (see
    :func:`dfacts_candidates`). First order in the perturbation; see the module docstring.
    """
    if not 0 < dx < 1:
        raise ValueError(f"dx must be in (0, 1), got {dx}")
    model = DCMeasurementModel(net, channels)
    inj = np.atleast_2d(np.asarray(injections, float))
    w = 1.0 / np.asarray(sigma, float)
    H = model.H().toarray()
    Q = sla.orth(H * w[:, None])
    # the measurement-space pattern g_l of a susceptance change on branch l (rows in channel
    # order: p_inj, p_from, p_to), whitened and projected off the column space
    G = _susceptance_patterns(net, channels) * w[:, None]
    R = G - Q @ (Q.T @ G)
    rr = np.einsum("ij,ij->j", R, R)
    b = net.dc_susceptance()
    # E[db^2] for x -> x (1 +- dx) with equal odds: db = b (1 / (1 +- dx) - 1)
    edb2 = b ** 2 * 0.5 * ((1 / (1 + dx) - 1) ** 2 + (1 / (1 - dx) - 1) ** 2)
    resp = InjectionResponse(model)
    out = np.zeros((net.n_branch, inj.shape[0]))
    cand = np.zeros(net.n_branch, bool)
    cand[dfacts_candidates(net)] = True
    for j, dp in enumerate(inj):
        a = np.zeros(net.n_bus)
        a[model.nonref] = resp.angles(dp)
        c = resp.vector(dp) * w
        energy = float(c @ c)
        if energy <= 0:
            continue
        dtheta = a[net.f] - a[net.t]
        out[:, j] = np.where(cand, edb2 * dtheta ** 2 * rr / energy, 0.0)
    return out


def _susceptance_patterns(net: Network, channels: MeasurementSet) -> np.ndarray:
    """``(m, n_branch)``: the change of every DC channel per unit of ``b_l (theta_f -
    theta_t)``: the line's flow channels and the injections at its two ends."""
    G = np.zeros((channels.size, net.n_branch))
    lines = np.arange(net.n_branch)
    pos = np.full(net.n_bus, -1)
    pos[channels.p_inj] = np.arange(channels.p_inj.size)
    for sign, end in ((1.0, net.f), (-1.0, net.t)):
        r = pos[end]
        ok = r >= 0
        G[r[ok], lines[ok]] += sign
    row = channels.p_inj.size
    for sign, chans in ((1.0, channels.p_from), (-1.0, channels.p_to)):
        G[row + np.arange(chans.size), chans] += sign
        row += chans.size
    return G


def place_dfacts(exposure: np.ndarray, count: int) -> list[int]:
    """Greedy choice of ``count`` branch positions maximising the smallest summed exposure
    over the attack directions (columns of ``exposure``); ties go to the lower position."""
    n, k = exposure.shape
    if not 0 <= count <= n:
        raise ValueError(f"count must be in [0, {n}], got {count}")
    chosen: list[int] = []
    total = np.zeros(k)
    free = np.ones(n, bool)
    for _ in range(count):
        score = np.min(total[None, :] + exposure, axis=1) + 1e-12 * exposure.sum(axis=1)
        score[~free] = -np.inf
        best = int(np.argmax(score))
        chosen.append(best)
        free[best] = False
        total += exposure[best]
    return chosen


__all__ = ["InjectionResponse", "dfacts_candidates", "line_exposure", "place_dfacts",
           "reading_sigma"]
