"""Meters: which quantities are measured, with what noise, and the checks a vector must pass.

A :class:`Meter` pairs a :mod:`gridopt` measurement model (AC ``h(x)`` or DC ``H theta``) with
per-channel standard deviations, draws noisy measurements ``z = h(x) + e`` from a power-flow
solution with a passed-in ``numpy.random.Generator``, and validates vectors before any
estimator sees them (wrong length, NaN or Inf channels raise :class:`MeasurementError` naming
the channels).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from detection.errors import MeasurementError
from gridopt import ACMeasurementModel, DCMeasurementModel, MeasurementSet, Network
from gridopt.measurement import CHANNEL_KINDS

# p.u. standard deviations per channel kind: common SCADA accuracy classes (power ~1 %,
# voltage magnitude ~0.4 % of 1 p.u.)
DEFAULT_SIGMA = {"p_inj": 0.01, "q_inj": 0.01, "p_from": 0.008, "q_from": 0.008,
                 "p_to": 0.008, "q_to": 0.008, "vm": 0.004}


class Meter:
    """A measurement set with its noise model, for the AC or the DC measurement model.

    ``sigma`` is one number for every channel, a ``{kind: sigma}`` mapping (kinds of
    :data:`gridopt.measurement.CHANNEL_KINDS`), or a full per-channel array.
    """

    def __init__(self, net: Network, channels: MeasurementSet | None = None, *,
                 model: str = "dc", sigma: float | Mapping[str, float] | np.ndarray | None = None,
                 x: np.ndarray | None = None) -> None:
        if model not in ("ac", "dc"):
            raise ValueError(f"model must be 'ac' or 'dc', got {model!r}")
        self.net, self.kind = net, model
        if channels is None:
            channels = MeasurementSet.dc_default(net) if model == "dc" else \
                MeasurementSet(p_inj=np.arange(net.n_bus), q_inj=np.arange(net.n_bus),
                               p_from=np.arange(net.n_branch), q_from=np.arange(net.n_branch),
                               vm=np.arange(net.n_bus))
        self.channels = channels
        if model == "ac":
            self.model: ACMeasurementModel | DCMeasurementModel = ACMeasurementModel(
                net, channels, x)
        else:
            self.model = DCMeasurementModel(net, channels)
        self.m = channels.size
        self.n = self.model.nonref.size if model == "dc" else self.model.n_state
        self.sigma = self._sigma(sigma)
        self.labels = channels.labels(net)
        self.x = None if x is None else np.asarray(x, float)

    def _sigma(self, sigma: float | Mapping[str, float] | np.ndarray | None) -> np.ndarray:
        if sigma is None:
            sigma = DEFAULT_SIGMA
        if isinstance(sigma, Mapping):
            unknown = set(sigma) - set(CHANNEL_KINDS)
            if unknown:
                raise ValueError(f"unknown channel kinds {sorted(unknown)}")
            parts = [np.full(getattr(self.channels, k).size, float(sigma.get(k, DEFAULT_SIGMA[k])))
                     for k in CHANNEL_KINDS]
            out = np.concatenate(parts)
        else:
            out = np.broadcast_to(np.asarray(sigma, float), (self.m,)).copy()
        if out.shape != (self.m,) or not np.all(np.isfinite(out)) or np.any(out <= 0):
            raise ValueError("sigma must be positive and finite for every channel")
        with np.errstate(over="ignore", under="ignore", divide="ignore"):
            weights = 1.0 / out ** 2
        if not np.all(np.isfinite(weights) & (weights > 0)):
            raise ValueError(f"sigma {float(out.min()):g} .. {float(out.max()):g}: the weights "
                             "1/sigma^2 overflow or vanish (sigma must be in about 1e-150 .. "
                             "1e150 p.u.)")
        return out

    @property
    def variances(self) -> np.ndarray:
        return self.sigma ** 2

    def set_reactance(self, x: np.ndarray | None) -> None:
        """Follow a D-FACTS change (in-service reactances, p.u.)."""
        self.x = None if x is None else np.asarray(x, float)
        if self.kind == "ac":
            self.model.set_reactance(x)

    def true_values(self, state: np.ndarray) -> np.ndarray:
        """Noise-free measurements: ``state`` is complex bus voltages (AC) or bus angles in
        radians (DC, all buses)."""
        if self.kind == "ac":
            return self.model.h(np.asarray(state, complex))
        return self.model.h(np.asarray(state, float), self.x)

    def measure(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``h(state)`` plus Gaussian noise with this meter's standard deviations."""
        return self.true_values(state) + rng.normal(size=self.m) * self.sigma

    def validate(self, z: np.ndarray) -> np.ndarray:
        """Return ``z`` as a float vector or raise :class:`MeasurementError` naming the fault."""
        arr = np.asarray(z, dtype=float)
        if arr.ndim != 1 or arr.size != self.m:
            raise MeasurementError(f"measurement vector has shape {arr.shape}; this meter has "
                                   f"{self.m} channels")
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            names = ", ".join(self.labels[i] for i in bad[:5])
            more = f" and {bad.size - 5} more" if bad.size > 5 else ""
            raise MeasurementError(f"{bad.size} non-finite channel(s): {names}{more}")
        return arr
