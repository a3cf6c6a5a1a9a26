"""Differential privacy of the uploaded encoder updates (``eq:dp_clip``) and its accounting.

Each client clips its update to L2 norm ``C`` and adds ``N(0, sigma^2 I)``
(:func:`privatize`). ``sigma`` is either given or derived per round from ``(epsilon, delta)``
as the paper does, ``sigma = C sqrt(2 ln(1.25 / delta)) / epsilon`` (the classical Gaussian
mechanism; :func:`sigma_for_epsilon`). The privacy spent over the rounds is *not* computed by
hand: :class:`PrivacyAccountant` composes the rounds with Opacus' Renyi-DP analysis (Mironov
2017; the conversion to ``(epsilon, delta)`` of Balle et al. 2020) exactly as Opacus'
``RDPAccountant`` does, with the noise multiplier ``sigma / C`` and the rounds' sample rate.
The analysis module (``opacus/accountants/analysis/rdp.py``, numpy and scipy only) is loaded
from Opacus' installation without importing the ``opacus`` package, whose engine pulls in
torch: the federation library, and so a server, stays torch-free.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import warnings
from pathlib import Path

import numpy as np

# the Renyi orders Opacus' RDPAccountant searches (its DEFAULT_ALPHAS)
RDP_ORDERS = [1 + x / 10.0 for x in range(1, 100)] + list(range(12, 64))
# tried only when the optimum is RDP_ORDERS' largest (very large noise: the optimal order grows
# like z sqrt(2 ln(1/delta))), so that every epsilon with an interior optimum stays as it was
RDP_ORDERS_HIGH = [float(round(64 * 1.25 ** k)) for k in range(1, 36)]


@functools.lru_cache(maxsize=1)
def _rdp_analysis():
    """Opacus' ``accountants/analysis/rdp.py``, loaded as a standalone module."""
    spec = importlib.util.find_spec("opacus")
    if spec is None or spec.origin is None:
        raise ImportError("the privacy accountant needs opacus (pip install opacus)")
    path = Path(spec.origin).parent / "accountants" / "analysis" / "rdp.py"
    mod_spec = importlib.util.spec_from_file_location("_brfed_opacus_rdp", path)
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    return module


def clip(update: np.ndarray, c: float) -> tuple[np.ndarray, float]:
    """``u * min(1, C / ||u||)`` and the original norm."""
    if c <= 0:
        raise ValueError(f"the clipping norm C must be positive, got {c}")
    if not np.all(np.isfinite(update)):
        raise ValueError("the update has NaN or Inf entries: it cannot be clipped")
    norm = float(np.linalg.norm(update))
    factor = min(1.0, c / norm) if norm > 0 else 1.0
    return update * factor, norm


def privatize(update: np.ndarray, c: float, sigma: float,
              rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """``eq:dp_clip``: clip to ``C``, add ``N(0, sigma^2 I)``; returns the upload and a note."""
    if sigma < 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    clipped, norm = clip(np.asarray(update, float), c)
    noisy = clipped + rng.normal(scale=sigma, size=clipped.shape) if sigma > 0 else clipped
    return noisy.astype(np.asarray(update).dtype, copy=False), {
        "norm": norm, "clipped": norm > c, "sigma": sigma, "noise_multiplier": sigma / c}


def sigma_for_epsilon(epsilon: float, delta: float, c: float) -> float:
    """The paper's per-round Gaussian-mechanism noise: ``C sqrt(2 ln(1.25 / delta)) / eps``.

    This is the classical bound (Dwork and Roth, Thm A.1): it holds for ``epsilon < 1`` and an
    L2 sensitivity of ``C`` — clients added or removed; if replacing a client's update is the
    neighbouring relation, the sensitivity is ``2C`` and ``c`` should be doubled. For
    ``epsilon >= 1`` it is not a guarantee (a warning says so); the accountant is the place to
    read the privacy actually spent.
    """
    if not (epsilon > 0 and 0 < delta < 1 and c > 0):
        raise ValueError("need epsilon > 0, 0 < delta < 1 and C > 0")
    if epsilon >= 1:
        warnings.warn("the classical Gaussian-mechanism formula is proven for epsilon < 1 only",
                      stacklevel=2)
    return c * math.sqrt(2.0 * math.log(1.25 / delta)) / epsilon


class PrivacyAccountant:
    """Cumulative ``(epsilon, delta)`` over federation rounds: Opacus' RDP accounting."""

    def __init__(self) -> None:
        self.history: list[tuple[float, float, int]] = []   # (noise multiplier, q, rounds)
        self.rounds = 0
        self.edge_order = False
        self.upper_edge_order = False
        self.optimal_order: float | None = None
        _rdp_analysis()                       # fail early if opacus is missing

    def step(self, sigma: float, c: float, rounds: int = 1, sample_rate: float = 1.0) -> None:
        """Account ``rounds`` rounds of the Gaussian mechanism with noise ``sigma``, clip ``C``;
        ``sample_rate`` is the probability that a client takes part in a round (1: every
        client every round; below 1 the subsampled mechanism's amplification applies)."""
        if not (np.isfinite(sigma) and sigma > 0):
            raise ValueError("sigma must be positive and finite for a finite privacy guarantee")
        if not (np.isfinite(c) and c > 0) or rounds < 1:
            raise ValueError("need a finite C > 0 and rounds >= 1")
        if not 0 < sample_rate <= 1:
            raise ValueError(f"sample_rate must be in (0, 1], got {sample_rate}")
        z = sigma / c
        if not np.isfinite(z):
            raise ValueError(f"the noise multiplier sigma / C = {sigma:g} / {c:g} overflows")
        hist = self.history
        if hist and hist[-1][0] == z and hist[-1][1] == sample_rate:
            hist[-1] = (z, sample_rate, hist[-1][2] + rounds)
        else:
            hist.append((z, sample_rate, rounds))
        self.rounds += rounds

    def epsilon(self, delta: float) -> float:
        """Cumulative epsilon at ``delta``. Afterwards ``optimal_order`` is the Renyi order
        that gave it, ``edge_order`` tells whether that was the smallest one tried (the noise
        is far too small for a meaningful guarantee) and ``upper_edge_order`` whether it was
        the largest even of :data:`RDP_ORDERS_HIGH` (the noise is so large that the true
        epsilon is smaller than the one returned)."""
        if not 0 < delta < 1:
            raise ValueError(f"delta must be in (0, 1), got {delta}")
        if self.rounds == 0:
            return 0.0
        eps, order, smallest = self._spent(RDP_ORDERS, delta)
        orders = RDP_ORDERS
        if order == RDP_ORDERS[-1]:
            orders = RDP_ORDERS + RDP_ORDERS_HIGH
            eps, order, smallest = self._spent(orders, delta)
        self.edge_order = smallest
        self.upper_edge_order = bool(order == orders[-1])
        self.optimal_order = float(order)
        # the conversion can dip below 0 at huge orders (noise so large that nothing leaks):
        # (eps < 0, delta)-DP implies (0, delta)-DP, which is what is reported
        return max(float(eps), 0.0)

    def _spent(self, orders: list[float], delta: float) -> tuple[float, float, bool]:
        """``(epsilon, optimal order, whether Opacus warned it was the smallest)``."""
        rdp_mod = _rdp_analysis()
        rdp = sum(rdp_mod.compute_rdp(q=q, noise_multiplier=z, steps=n, orders=orders)
                  for z, q, n in self.history)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            eps, order = rdp_mod.get_privacy_spent(orders=orders, rdp=rdp, delta=delta)
        return eps, order, any("smallest alpha" in str(w.message) for w in caught)

    def state_dict(self) -> dict:
        return {"history": [list(h) for h in self.history], "rounds": self.rounds}

    def load_state_dict(self, d: dict) -> None:
        self.history = [(float(z), float(q), int(n)) for z, q, n in d["history"]]
        self.rounds = int(d["rounds"])


def cumulative_epsilon(sigma: float, c: float, rounds: int, delta: float) -> tuple[float, bool]:
    """``(epsilon, edge_order)`` after ``rounds`` full-participation rounds with noise
    ``sigma`` and clip ``C`` (see :meth:`PrivacyAccountant.epsilon`)."""
    acc = PrivacyAccountant()
    acc.step(sigma, c, rounds)
    return acc.epsilon(delta), acc.edge_order
