"""Microgrids and the ``ieee30`` / ``ieee118`` cluster presets of the paper's experimental setup.

A :class:`Microgrid` is a base case with its devices (D-FACTS lines, BES units), its boundary
bus (where the net tie-line export is imposed as a load), its upstream-grid connection (the
generators at the slack bus), and its loads over the day: the true ones, which the physics
sees, and the operator's day-ahead forecast, which it falls back on when it distrusts its
state estimate.

Where the paper is silent, the presets follow documented rules:

* **Loads.** The IEEE RTS-79 winter-weekday hourly load curve (percent of the daily peak)
  interpolated to 48 half-hours is the forecast, the case's loads being the peak. Each
  microgrid serves a different mix of the same feeders: every bus load is multiplied by a
  factor drawn once from ``U(1 - load_mix, 1 + load_mix)`` and the mix is rescaled to the
  case's total. The true load deviates from the forecast by a per-bus AR(1) process
  (``rho = load_ar``, stationary standard deviation ``load_noise``), drawn once from the
  preset's seed: baseline loads are restored at every episode, as Algorithm 1 says, and the
  deviation persists from one half-hour to the next, as real forecast errors do (so a recent
  state estimate is a better guide to the next step's loads than the forecast).
* **Local generation.** Each microgrid imports from the upstream grid at its slack bus (the
  grid connection is rated for the whole peak load). Its local generators are derated
  proportionally so that they cover ``local_capacity`` (default 90 %) of the peak load: an
  islanded microgrid must shed load at the peak hours, as one that relies on its grid
  connection does, and can ride through the rest of the day.
* **D-FACTS lines.** Placed where they best expose the attacks the microgrid has to fear
  (:func:`gridopt.mtd.place_dfacts`): the lines that maximise the smallest expected principal
  angle between the perturbed column space and the two stealthy directions of the attack
  model — a load-level change (every load scaled, balanced at the grid connection) and a
  falsified tie exchange at the boundary bus — under random maximal changes (+-20 %, what
  distributed series reactors are rated for). Meters are accurate to 1 % of their nominal
  reading (at least 0.2 MW on a 100 MVA base).
* **BES on the 118-bus case.** Six units per microgrid at the largest-load buses, microgrid
  ``i`` starting at load rank ``i``; sized by the ratio of average load per load bus of
  case118 to case30 (about 4x): 12 MW, 40-48 MWh.
* **Tie capacities.** 5 % of the base case's total load per tie (9.5 MW on 30-bus, 212 MW on
  118-bus).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from gridopt import idx
from gridopt.cases import Case, load_case
from gridopt.devices import BESUnit, DFactsLine
from gridopt.errors import NetworkError
from gridopt.measurement import DCMeasurementModel, MeasurementSet
from gridopt.network import Network

K_STEPS = 48
DT_H = 24.0 / K_STEPS

# IEEE RTS-79 (Reliability Test System, 1979), Table 4: winter weekday, percent of daily peak,
# hours 1-24
RTS79_WINTER_WEEKDAY = (67, 63, 60, 59, 59, 60, 74, 86, 95, 96, 96, 95, 95, 95, 93, 94, 99,
                        100, 100, 96, 91, 83, 73, 63)

# the federated topology of the paper: MG1-{2,3}, MG2-{1,3,4}, MG3-{1,2,4}, MG4-{2,3}
PAPER_TOPOLOGY = ((0, 1), (0, 2), (1, 2), (1, 3), (2, 3))


def daily_profile(k_steps: int = K_STEPS) -> np.ndarray:
    """The RTS-79 winter-weekday curve as fractions of peak, at ``k_steps`` per day."""
    hours = np.arange(24) + 0.5
    t = (np.arange(k_steps) + 0.5) * 24.0 / k_steps
    return np.interp(t, hours, np.asarray(RTS79_WINTER_WEEKDAY, float) / 100.0, period=24.0)


@dataclass
class Microgrid:
    """One microgrid: a base case with its devices and its loads over the day.

    ``load_scale[k, b]`` multiplies the case's load at bus ``b`` in step ``k`` (the truth);
    ``forecast_scale[k, b]`` is the operator's day-ahead forecast of the same.
    """

    name: str
    case: Case
    dfacts: list[DFactsLine]
    bes: list[BESUnit]
    boundary_bus: int
    load_scale: np.ndarray
    forecast_scale: np.ndarray | None = None
    upstream_gens: tuple[int, ...] | str = "ref"
    network: Network = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.network = Network(self.case)
        if self.load_scale.ndim != 2 or self.load_scale.shape[1] != self.case.n_bus:
            raise NetworkError(f"{self.name}: load_scale must be (K, {self.case.n_bus})")
        if self.forecast_scale is None:
            self.forecast_scale = self.load_scale.copy()
        if self.forecast_scale.shape != self.load_scale.shape:
            raise NetworkError(f"{self.name}: forecast_scale must have load_scale's shape")
        self.case.bus_index(self.boundary_bus)          # raises if unknown

    @property
    def k_steps(self) -> int:
        return self.load_scale.shape[0]

    def loads(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The true ``(Pd, Qd)`` in MW / MVAr at step ``k`` (constant power factor)."""
        s = self.load_scale[k % self.k_steps]
        return self.case.bus[:, idx.PD] * s, self.case.bus[:, idx.QD] * s

    def forecast(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The operator's forecast ``(Pd, Qd)`` at step ``k``."""
        s = self.forecast_scale[k % self.k_steps]
        return self.case.bus[:, idx.PD] * s, self.case.bus[:, idx.QD] * s

    @property
    def peak_load_mw(self) -> float:
        return float(np.max(self.load_scale @ np.maximum(self.case.bus[:, idx.PD], 0.0)))


@functools.lru_cache(maxsize=8)
def dfacts_ranking(case_name: str, dx: float = 0.2, sigma: float = 0.01) -> tuple[int, ...]:
    """In-service branch rows (1-based), best first, by the principal angle a ``+dx`` change
    opens between the whitened DC Jacobians (default measurements: injections and flows).

    The attack-agnostic ranking (the whole column space); the presets place their devices
    with the attack-aware :func:`gridopt.mtd.place_dfacts` instead."""
    case = load_case(case_name)
    net = Network(case)
    model = DCMeasurementModel(net, MeasurementSet.dc_default(net))
    H0 = model.H().toarray() / sigma
    Q0 = sla.orth(H0)
    scores = np.zeros(net.n_branch)
    for pos in range(net.n_branch):
        x = net.x0.copy()
        x[pos] *= 1.0 + dx
        H1 = model.H(x).toarray() / sigma
        scores[pos] = _rank_one_angle(Q0, H1, H1 - H0)
    order = np.argsort(-scores, kind="stable")
    return tuple(int(net.branch_rows[p]) + 1 for p in order)


def _rank_one_angle(Q0: np.ndarray, H1: np.ndarray, D: np.ndarray) -> float:
    """The one non-zero principal angle between ``Col(Q0)`` and ``Col(H1)`` when
    ``H1 = H0 + D`` with ``D = u v'`` of rank one (a single line's susceptance change):
    ``sin(theta) = ||(I - Q0 Q0') u|| * sqrt(v' (H1'H1)^-1 v)``."""
    j = int(np.argmax(np.einsum("ij,ij->j", D, D)))
    u = D[:, j].copy()
    if not np.any(u):
        return 0.0
    v = D.T @ u / (u @ u)
    u_out = u - Q0 @ (Q0.T @ u)
    y = sla.solve(H1.T @ H1, v, assume_a="pos")
    return float(np.arcsin(min(1.0, np.linalg.norm(u_out) * np.sqrt(max(v @ y, 0.0)))))


def ar1_deviations(rng: np.random.Generator, k_steps: int, n_bus: int, sd: float,
                   rho: float) -> np.ndarray:
    """``(k_steps, n_bus)`` multiplicative load factors ``1 + d`` with ``d`` a stationary
    AR(1) per bus (``sd`` its standard deviation, ``rho`` the step-to-step correlation),
    clipped to [0.5, 1.5]."""
    if not 0 <= rho < 1:
        raise ValueError(f"load_ar must be in [0, 1), got {rho}")
    if sd < 0:
        raise ValueError(f"load_noise must be >= 0, got {sd}")
    d = np.empty((k_steps, n_bus))
    d[0] = rng.normal(0.0, sd, n_bus)
    innov = sd * np.sqrt(1.0 - rho ** 2)
    for k in range(1, k_steps):
        d[k] = rho * d[k - 1] + rng.normal(0.0, innov, n_bus)
    return np.clip(1.0 + d, 0.5, 1.5)


@dataclass
class ClusterPreset:
    """A cluster's microgrids, tie topology and tie capacities (MW), as the env builds it."""

    name: str
    microgrids: list[Microgrid]
    ties: tuple[tuple[int, int], ...]
    tie_capacity_mw: float
    v_band: tuple[float, float] = (0.94, 1.06)
    warmup_steps: int = 200
    dt_h: float = DT_H
    meter_accuracy: float = 0.01
    meter_floor: float = 0.002
    # the stealth budget of the scenario's load-level attacker (fraction of the load): the
    # largest that keeps its ramp inside the detectors' calibrated variation, measured by
    # benchmarks/bench_defence.py (the 118-bus MGs' 53 generators follow their loads so
    # closely that a 15 % picture shows; 5 % of a 4.2 GW MG is still 212 MW), and of its tie
    # falsification (a fraction of one tie's capacity, drawn per burst): on the 118-bus MGs a
    # phantom exchange balanced at the grid connection alone is unnatural beyond ~half a tie
    attack_tau: float = 0.15
    attack_tie: tuple[float, float] = (0.5, 1.0)

    def neighbours(self, i: int) -> list[int]:
        return sorted({b for a, b in self.ties if a == i} | {a for a, b in self.ties if b == i})


def _derate_local_generation(case: Case, peak_mw: float, local_capacity: float) -> None:
    """Upstream (slack-bus) generators rated for the whole peak; local ones scaled to cover
    ``local_capacity`` of it (in place)."""
    net = Network(case)
    gen = case.gen
    on = net.gen_rows
    ref = net.bus_types.ref
    up = on[np.isin(net.gen_bus, ref)]
    local = np.setdiff1d(on, up)
    pmax_local = float(np.sum(gen[local, idx.PMAX]))
    if local.size and pmax_local > 0:
        f = local_capacity * peak_mw / pmax_local
        gen[local, idx.PMAX] *= f
        gen[local, idx.PMIN] = np.minimum(gen[local, idx.PMIN], gen[local, idx.PMAX])
        gen[local, idx.PG] = np.clip(gen[local, idx.PG], gen[local, idx.PMIN],
                                     gen[local, idx.PMAX])
    if up.size:
        gen[up, idx.PMAX] = np.maximum(gen[up, idx.PMAX], peak_mw / up.size)


def attack_directions(case: Case, boundary_bus: int, level: float = 0.1,
                      tie_mw: float | None = None) -> np.ndarray:
    """The two stealthy injection patterns (p.u., per bus) the D-FACTS placement protects
    against: every load ``level`` higher, and ``tie_mw`` more export at the boundary bus
    (default: 5 % of the total load), both balanced at the grid connection."""
    pd = case.bus[:, idx.PD] / case.base_mva
    load = np.where(pd > 0, -level * pd, 0.0)
    tie = np.zeros(case.n_bus)
    total = float(np.sum(np.maximum(pd, 0.0)))
    tie[case.bus_index([boundary_bus])[0]] = -(0.05 * total if tie_mw is None
                                               else tie_mw / case.base_mva)
    return np.vstack([load, tie])


def preset(name: str, seed: int = 0, *, load_noise: float = 0.05, load_ar: float = 0.9,
           load_mix: float = 0.3, local_capacity: float = 0.9, k_steps: int = K_STEPS,
           meter_accuracy: float = 0.01, meter_floor: float = 0.002) -> ClusterPreset:
    """The ``ieee30`` or ``ieee118`` cluster of four microgrids (see the module docstring)."""
    from gridopt.mtd import line_exposure, place_dfacts, reading_sigma

    if name not in ("ieee30", "ieee118"):
        raise ValueError(f"unknown preset {name!r}: ieee30 or ieee118")
    if not 0 < local_capacity:
        raise ValueError(f"local_capacity must be positive, got {local_capacity}")
    if not 0 <= load_mix < 1:
        raise ValueError(f"load_mix must be in [0, 1), got {load_mix}")
    rng = np.random.default_rng(seed)
    base = daily_profile(k_steps)
    if name == "ieee30":
        case_name, counts, boundary, warmup = "case30", (5, 6, 4, 5), 22, 200
        bes_spec = [[(10, 10.0, 3.0), (20, 12.0, 3.0), (25, 8.0, 3.0)]] * 4
    else:
        case_name, counts, boundary, warmup = "case118", (10, 11, 12, 10), 44, 280
        case = load_case(case_name)
        pd = case.bus[:, idx.PD]
        by_load = case.bus_numbers[np.argsort(-pd, kind="stable")]
        by_load = [int(b) for b in by_load if b != boundary]
        sizes = (40.0, 48.0, 44.0, 40.0, 48.0, 44.0)
        bes_spec = [[(by_load[i + j], sizes[j], 12.0) for j in range(6)] for i in range(4)]
    mgs = []
    for i in range(4):
        case = load_case(case_name)
        case.name = f"{case_name}_mg{i + 1}"
        pd = case.bus[:, idx.PD]
        mix = rng.uniform(1.0 - load_mix, 1.0 + load_mix, case.n_bus)
        pos = pd > 0
        total = float(pd[pos].sum())
        if total > 0:                  # a different mix of the same feeders, same total
            scale = mix[pos] * total / float(np.sum(pd[pos] * mix[pos]))
            case.bus[pos, idx.PD] *= scale
            case.bus[pos, idx.QD] *= scale          # constant power factor
        truth = base[:, None] * ar1_deviations(rng, k_steps, case.n_bus, load_noise, load_ar)
        forecast = np.repeat(base[:, None], case.n_bus, axis=1)
        peak = float(np.max(truth @ np.maximum(pd, 0.0)))
        _derate_local_generation(case, peak, local_capacity)
        net = Network(case)
        chans = MeasurementSet.dc_default(net)
        sigma = reading_sigma(net, chans, meter_accuracy, meter_floor)
        exposure = line_exposure(net, chans, sigma, attack_directions(case, boundary))
        rows = [int(net.branch_rows[p]) + 1 for p in place_dfacts(exposure, counts[i])]
        dfacts = [DFactsLine(r, -0.2, 0.2) for r in rows]
        bes = [BESUnit(b, e, p) for b, e, p in bes_spec[i]]
        mgs.append(Microgrid(f"mg_{i + 1}", case, dfacts, bes, boundary, truth, forecast))
    total = float(np.sum(load_case(case_name).bus[:, idx.PD]))
    return ClusterPreset(name, mgs, PAPER_TOPOLOGY, 0.05 * total, warmup_steps=warmup,
                         meter_accuracy=meter_accuracy, meter_floor=meter_floor,
                         attack_tau=0.15 if name == "ieee30" else 0.05,
                         attack_tie=(0.5, 1.0) if name == "ieee30" else (0.25, 0.5))
