"""The observation of one microgrid (``eq:obs``) as a fixed-length vector shared by all MGs.

Every microgrid of a cluster is a copy of one base case, so bus- and generator-level features
have one length everywhere; the parts that depend on an MG's own devices (how many batteries,
which lines carry D-FACTS, how many neighbours) enter only as summaries. The federated encoder
therefore has the same input size in every MG and nothing in its shape reveals a device count
or placement (structural privacy).

Layout (``n_bus = nb``, ``n_gen = ng`` of the base case):

==========================  =====  ========================================================
block                       size   value
==========================  =====  ========================================================
``V``                       nb     ``(|V| - 1) / 0.1`` (AC check, or 1 p.u. on fallback)
``p_g``                     ng     generator output / its Pmax (0 where Pmax = 0)
``D``                       nb     the operator's believed load for the next step / the bus's
                                   peak load, 0 if none (its state estimate, or the forecast
                                   after a flagged step: what it will dispatch on)
``SOC``                     4      mean, min, max SOC fraction; net BES power / total rating
``eta``                     1      the detector's anomaly score of the previous step
``I_iso``                   2      islanded (0/1); hold steps left / T_iso_min
``p_tie``                   2      net export / total tie capacity; gross exchange / capacity
``imbalance``               1      10 x the last step's metered import deviation from the schedule
                                   / the mean load (what the settlement reveals, a step late)
time                        2      ``sin``, ``cos`` of the time of day
MTD effort                  1      mean ``|dx| / dx_max`` of the applied D-FACTS set-points
==========================  =====  ========================================================

Every entry is clipped to ``[-CLIP, CLIP]`` so that it always lies in the observation space;
the builder counts what it had to repair (``nonfinite``: NaN/Inf entries replaced, ``clipped``:
finite entries beyond the clip), so that a test or a run can tell a healthy feature stream from
one the clipping hides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CLIP = 5.0


@dataclass
class ObsInputs:
    vm: np.ndarray
    pg_mw: np.ndarray           # per in-service generator
    pd_mw: np.ndarray           # per bus
    soc_frac: np.ndarray        # per BES
    bes_mw: np.ndarray          # net discharge per BES
    eta: float
    islanded: bool
    hold: int
    export_mw: float
    gross_tie_mw: float
    step: int
    mtd_effort: float
    imbalance_mw: float = 0.0


class ObservationBuilder:
    """Fixed-length features for microgrids that share one base case."""

    def __init__(self, n_bus: int, pmax_mw: np.ndarray, peak_pd_mw: np.ndarray,
                 bes_rating_mw: np.ndarray, tie_capacity_mw: float, t_iso_min: int,
                 k_steps: int, load_scale_mw: float = 1.0) -> None:
        self.n_bus, self.n_gen = n_bus, pmax_mw.size
        self.pmax = np.where(pmax_mw > 0, pmax_mw, np.inf)
        self.peak = np.where(peak_pd_mw > 0, peak_pd_mw, np.inf)
        self.bes_total = max(float(np.sum(bes_rating_mw)), 1e-9)
        self.tie_capacity = max(float(tie_capacity_mw), 1e-9)
        self.load_scale = max(float(load_scale_mw), 1e-9)
        self.t_iso_min, self.k_steps = t_iso_min, k_steps
        self.size = 2 * n_bus + self.n_gen + 13
        self.nonfinite = 0
        self.clipped = 0

    def build(self, x: ObsInputs) -> np.ndarray:
        soc = x.soc_frac if x.soc_frac.size else np.zeros(1)
        angle = 2 * np.pi * (x.step % self.k_steps) / self.k_steps
        nb, ng = self.n_bus, self.n_gen
        obs = np.empty(self.size)
        # the per-bus and per-generator blocks computed into their slices, the scalars after
        np.subtract(x.vm, 1.0, out=obs[:nb])
        obs[:nb] /= 0.1
        np.divide(x.pg_mw, self.pmax, out=obs[nb:nb + ng])
        np.divide(x.pd_mw, self.peak, out=obs[nb + ng:2 * nb + ng])
        obs[2 * nb + ng:] = (
            soc.mean(), soc.min(), soc.max(), float(np.sum(x.bes_mw)) / self.bes_total,
            x.eta,
            float(x.islanded), x.hold / self.t_iso_min,
            x.export_mw / self.tie_capacity, x.gross_tie_mw / self.tie_capacity,
            10.0 * x.imbalance_mw / self.load_scale,
            np.sin(angle), np.cos(angle),
            x.mtd_effort)
        finite = np.isfinite(obs)
        if not finite.all():
            self.nonfinite += int(np.sum(~finite))
            obs = np.nan_to_num(obs, nan=0.0, posinf=CLIP, neginf=-CLIP)
        self.clipped += int(np.count_nonzero(finite & (np.abs(obs) > CLIP)))
        return np.clip(obs, -CLIP, CLIP).astype(np.float32)
