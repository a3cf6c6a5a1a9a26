"""False-data-injection attacks (``eq:fdi``: ``z~ = z + c``) and the burst process that times them.

* :class:`SparseAttack` — a fraction ``rho`` of the channels, each moved by a random fraction
  of its own value (at least of its noise level, so a near-zero channel is not a no-op).
* :class:`StealthyAttack` — ``c = H_att a`` (DC) or ``c = h_att(x + dx) - h_att(x)`` (AC), where
  ``H_att`` / ``h_att`` use the reactances the attacker *knows* (:class:`Knowledge`): the base
  topology, the configuration ``K`` steps ago, or the exact current one. With exact knowledge
  the attack is invisible to any residual test; moving-target defence is what breaks it.
  ``targets`` restricts ``a`` (or ``dx``) to chosen buses' states.
* :class:`LoadLevelAttack` — the environment's stealthy attack, with a target: it makes the
  operator believe every load is a fraction ``gamma`` higher (or lower) than it is, and its
  tie exchange ``tie_mw`` larger, so that the operator mis-schedules its import (see the
  class docstring for the sizing rule and its sources). The measurement change is the
  DC-consistent ``c = H_att a`` of that injection pattern (:class:`gridopt.mtd.
  InjectionResponse`), so it is invisible to a residual test that uses ``H_att``.
* :class:`BurstProcess` — a burst starts with probability ``p_atk`` when none is active and
  lasts ``U{L_min..L_max}`` steps; the attack vector is redrawn every step of the burst.

Every random draw takes a ``numpy.random.Generator`` passed in by the caller.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from gridopt import ACMeasurementModel
from gridopt.mtd import InjectionResponse


@dataclass(frozen=True)
class Knowledge:
    """What the attacker knows of the defender's D-FACTS configuration.

    ``"base"``: the base topology; ``"lag:K"``: the configuration ``K`` steps ago (the base
    one while the history is shorter); ``"exact"``: the current one (``lag:0``).
    """

    mode: str
    lag: int = 0

    @classmethod
    def parse(cls, text: str) -> Knowledge:
        t = text.strip().lower()
        if t in ("base", "exact"):
            return cls(t, 0)
        if t.startswith("lag:"):
            try:
                k = int(t[4:])
            except ValueError:
                raise ValueError(f"knowledge '{text}': K in lag:K must be an integer") from None
            if k < 0:
                raise ValueError(f"knowledge '{text}': K must be >= 0")
            return cls("exact", 0) if k == 0 else cls("lag", k)
        raise ValueError(f"knowledge '{text}' is not one of base, lag:K, exact")

    def __str__(self) -> str:
        return f"lag:{self.lag}" if self.mode == "lag" else self.mode

    def reactances(self, history: ConfigHistory) -> np.ndarray:
        """The reactances the attacker builds its attack on."""
        if self.mode == "base":
            return history.base
        if self.mode == "exact":
            return history.current
        return history.ago(self.lag)


class ConfigHistory:
    """The defender's D-FACTS configurations (in-service reactances), newest last."""

    def __init__(self, base: np.ndarray, maxlen: int = 64) -> None:
        self.base = np.asarray(base, float).copy()
        self._items: deque[np.ndarray] = deque([self.base], maxlen=maxlen)

    def push(self, x: np.ndarray) -> None:
        self._items.append(np.asarray(x, float).copy())

    @property
    def current(self) -> np.ndarray:
        return self._items[-1]

    def ago(self, k: int) -> np.ndarray:
        """The configuration ``k`` steps before the current one (the base if unknown)."""
        return self._items[-1 - k] if k < len(self._items) else self.base

    def __len__(self) -> int:
        return len(self._items)


@dataclass(frozen=True)
class SparseAttack:
    """``rho`` of the channels, each changed by ``U(magnitude) * max(|z_i|, sigma_i)``, random
    sign."""

    rho: float = 0.1
    magnitude: tuple[float, float] = (0.1, 0.3)

    def __post_init__(self) -> None:
        if not 0.0 < self.rho <= 1.0:
            raise ValueError(f"rho must be in (0, 1], got {self.rho}")
        lo, hi = self.magnitude
        if not 0.0 <= lo <= hi:
            raise ValueError(f"magnitude must be 0 <= low <= high, got {self.magnitude}")

    def vector(self, z: np.ndarray, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        m = z.size
        k = max(1, int(round(self.rho * m)))
        chans = rng.choice(m, size=k, replace=False)
        size = rng.uniform(*self.magnitude, size=k) * np.maximum(np.abs(z[chans]), sigma[chans])
        c = np.zeros(m)
        c[chans] = size * rng.choice((-1.0, 1.0), size=k)
        return c


@dataclass(frozen=True)
class StealthyAttack:
    """A column-space attack built on the attacker's model.

    ``scale`` is the standard deviation of the angle shift ``a`` (radians) on each targeted
    bus; AC attacks also shift ``|V|`` by ``vm_scale`` (p.u.). ``targets`` are internal bus
    indices (default: every non-reference bus).
    """

    knowledge: Knowledge = field(default_factory=lambda: Knowledge("base"))
    scale: float = 0.02
    vm_scale: float = 0.0
    targets: tuple[int, ...] | None = None

    def _mask(self, nonref: np.ndarray, n_bus: int) -> np.ndarray:
        if self.targets is None:
            return np.ones(nonref.size, bool)
        t = np.asarray(self.targets, np.int64)
        if t.size == 0 or t.min() < 0 or t.max() >= n_bus:
            raise ValueError(f"targets must be bus indices in [0, {n_bus})")
        mask = np.isin(nonref, t)
        if not mask.any():
            raise ValueError("targets contain only the reference bus, whose angle is fixed")
        return mask

    def dc_vector(self, H_att: np.ndarray, nonref: np.ndarray, n_bus: int,
                  rng: np.random.Generator) -> np.ndarray:
        """``c = H_att a`` with ``a`` nonzero on the targeted states only."""
        mask = self._mask(nonref, n_bus)
        a = np.zeros(nonref.size)
        a[mask] = rng.normal(scale=self.scale, size=int(mask.sum()))
        return np.asarray(H_att @ a).ravel()

    def ac_vector(self, model_att: ACMeasurementModel, v: np.ndarray,
                  rng: np.random.Generator, va_ref: float = 0.0) -> np.ndarray:
        """``c = h_att(x + dx) - h_att(x)`` at the operating point ``v`` the attacker sees."""
        nonref, nb = model_att.nonref, model_att.net.n_bus
        mask = self._mask(nonref, nb)
        x = model_att.state_from_voltage(v)
        dx = np.zeros_like(x)
        dx[:nonref.size][mask] = rng.normal(scale=self.scale, size=int(mask.sum()))
        if self.vm_scale > 0:
            buses = nonref[mask]
            dx[nonref.size + buses] = rng.normal(scale=self.vm_scale, size=buses.size)
        return (model_att.h(model_att.voltage_from_state(x + dx, va_ref))
                - model_att.h(model_att.voltage_from_state(x, va_ref)))


@dataclass(frozen=True)
class LoadLevelAttack:
    """A stealthy attack with a target: the operator's picture of its loads and tie exchange.

    During a burst the attacker, who holds the microgrid's meters and its tie-schedule
    channel, makes the state estimator see every load a fraction ``gamma`` higher (``sign``
    +1) or lower (-1) than it is and the tie export ``tie_mw`` larger, each balanced by a
    phantom change of the import at the grid connection (the reference bus), so that the
    picture is a physically consistent one under the attacker's model: ``c = H_att a`` with
    ``B_att a = dp`` (:class:`gridopt.mtd.InjectionResponse`). The operator then schedules
    its next import for loads that are not there (and its present one for a tie flow that is
    not there), and pays the difference at the imbalance price.

    Sizing. ``gamma`` is bounded by ``tau`` of the current load, the load-redistribution
    attack's bound ``|dD| <= tau D`` (Yuan, Li & Ren 2011, "Modeling load redistribution
    attacks in power systems", IEEE Trans. Smart Grid). The attacked picture stays inside the
    natural variation the defender's detectors were calibrated on, as a data-driven attacker
    that has profiled historical measurements keeps it (Kim, Tong & Thomas 2015, "Subspace
    methods for data attack on state estimation", IEEE Trans. Signal Process.): the shift is
    along the daily load-level direction, which dominates that variation, and towards the
    day's mean (``sign = -sign(load level - mean level)``: a lighter picture at the peak, a
    heavier one at night, and clipped so that the believed load level stays inside the day's
    range of levels, shrunk by ``envelope`` of that range at each end); and it ramps up over the
    first ``ramp`` steps of a burst and down over its last ``ramp`` steps,
    ``gamma_j = tau * min(1, (j + 1) / ramp, (L - j) / ramp)``, so that the mis-dispatch the
    attack causes never shows as a jump the model-free detectors could see (the operator
    always finds the state it planned for, one step late). The tie falsification is ``tie_mw
    = sign * U(tie_fraction) * capacity`` (one tie's capacity: a net exchange the MG sees in
    normal operation, so the masked boundary meters stay inside their natural range) for the
    whole burst, and stops when the microgrid islands (no schedule is exchanged over an open
    breaker).
    """

    tau: float = 0.15
    ramp: int = 3
    sign_rule: str = "toward_mean"         # or "random"
    tie_fraction: tuple[float, float] = (0.5, 1.0)
    envelope: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 <= self.tau < 1.0:
            raise ValueError(f"tau must be in [0, 1), got {self.tau}")
        if self.ramp < 1:
            raise ValueError(f"ramp must be >= 1, got {self.ramp}")
        if self.sign_rule not in ("toward_mean", "random"):
            raise ValueError("sign_rule must be 'toward_mean' or 'random'")
        lo, hi = self.tie_fraction
        if not 0.0 <= lo <= hi:
            raise ValueError(f"tie_fraction must satisfy 0 <= low <= high, got "
                             f"{self.tie_fraction}")

    def gamma(self, burst: BurstState) -> float:
        """The fraction of ``tau`` applied at this step of the burst (0 outside bursts)."""
        if not burst.active:
            return 0.0
        j, length, r = burst.step_in_burst, max(burst.length, 1), self.ramp
        return self.tau * min(1.0, (j + 1) / r, (length - j) / r)

    def within(self, gamma: float, level: float, low: float, high: float) -> float:
        """``gamma`` clipped so that the believed level ``(1 + gamma) level`` stays inside
        ``[low, high]`` shrunk by ``envelope`` of its width (never reversing its sign)."""
        if level <= 0 or gamma == 0:
            return gamma
        pad = self.envelope * (high - low)
        lo, hi = low + pad, high - pad
        if gamma > 0:
            return float(min(gamma, max(hi / level - 1.0, 0.0)))
        return float(max(gamma, min(lo / level - 1.0, 0.0)))

    def draw_sign(self, level: float, mean_level: float, rng: np.random.Generator) -> float:
        """The direction of a new burst: towards the day's mean load level (or at random)."""
        if self.sign_rule == "random" or level == mean_level:
            return float(rng.choice((-1.0, 1.0)))
        return -1.0 if level > mean_level else 1.0

    def draw_tie(self, capacity_mw: float, rng: np.random.Generator) -> float:
        """The tie falsification's size (MW) for a new burst."""
        return float(rng.uniform(*self.tie_fraction) * capacity_mw)

    @staticmethod
    def injection_change(loads_pu: np.ndarray, gamma: float, boundary: int | None,
                         tie_pu: float) -> np.ndarray:
        """``dp`` (p.u. per bus): loads ``gamma`` higher and ``tie_pu`` more export."""
        dp = -gamma * np.maximum(np.asarray(loads_pu, float), 0.0)
        if boundary is not None:
            dp[boundary] -= tie_pu
        return dp

    @staticmethod
    def vector(response: InjectionResponse, dp: np.ndarray,
               x_att: np.ndarray | None) -> np.ndarray:
        """``c = H_att a`` for the injection change ``dp`` under the attacker's reactances."""
        return response.vector(dp, x_att)


@dataclass
class BurstState:
    """The attack state of one step."""

    active: bool
    kind: str | None           # "sparse" / "stealthy" while active
    burst_id: int              # -1 when inactive
    step_in_burst: int         # 0-based position inside the burst
    length: int = 0            # the burst's duration in steps (0 when inactive)


class BurstProcess:
    """Temporally coherent attack bursts (``p_atk``, ``[L_min, L_max]`` steps).

    ``kinds`` weights the attack type drawn at the start of each burst.
    """

    def __init__(self, p_atk: float = 0.45, l_min: int = 3, l_max: int = 8,
                 kinds: dict[str, float] | None = None) -> None:
        if not 0.0 <= p_atk <= 1.0:
            raise ValueError(f"p_atk must be in [0, 1], got {p_atk}")
        if not 1 <= l_min <= l_max:
            raise ValueError(f"need 1 <= L_min <= L_max, got [{l_min}, {l_max}]")
        kinds = kinds or {"sparse": 0.5, "stealthy": 0.5}
        total = float(sum(kinds.values()))
        if total <= 0 or any(w < 0 for w in kinds.values()):
            raise ValueError("attack kind weights must be non-negative with a positive sum")
        self.p_atk, self.l_min, self.l_max = p_atk, l_min, l_max
        self.kinds = list(kinds)
        self.weights = np.array([kinds[k] / total for k in self.kinds])
        self.reset()

    def reset(self) -> None:
        self._remaining, self._kind, self._id, self._pos = 0, None, -1, 0
        self._length = 0
        self._next_id = 0

    def step(self, rng: np.random.Generator) -> BurstState:
        if self._remaining == 0 and rng.random() < self.p_atk:
            self._remaining = int(rng.integers(self.l_min, self.l_max + 1))
            self._length = self._remaining
            self._kind = self.kinds[int(rng.choice(len(self.kinds), p=self.weights))]
            self._id, self._pos = self._next_id, 0
            self._next_id += 1
        if self._remaining == 0:
            return BurstState(False, None, -1, 0)
        state = BurstState(True, self._kind, self._id, self._pos, self._length)
        self._remaining -= 1
        self._pos += 1
        return state

    def state_dict(self) -> dict:
        return {"remaining": self._remaining, "kind": self._kind, "id": self._id,
                "pos": self._pos, "next_id": self._next_id, "length": self._length}

    def load_state_dict(self, d: dict) -> None:
        self._remaining, self._kind, self._id = d["remaining"], d["kind"], d["id"]
        self._pos, self._next_id = d["pos"], d["next_id"]
        self._length = d.get("length", self._pos + self._remaining)
