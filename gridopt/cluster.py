"""The cluster of microgrids: tie-line settlement, islanding hysteresis, islanding events.

* :func:`settle_ties` — each pair's requests ``p_ij`` (``i`` offers to export to ``j``) settle to
  ``P_ij = (p_ij - p_ji) / 2`` within the tie's capacity, zero if either side is islanded; the
  net export of ``i`` becomes a load at its boundary bus.
* :class:`IslandingController` — ``eq:island``: engage when ``alpha > tau_iso``; once engaged,
  stay islanded for at least ``T_iso_min`` steps, then while ``alpha > tau_iso``.
* :class:`IslandingEventTracker` — logs every islanding event of a microgrid with pre / during /
  post snapshots (power balance, voltage profile, cost) of it and its neighbours, and yields the
  statistics of the paper's ``tab:island_real``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


def settle_ties(requests: dict[tuple[int, int], float], ties: Sequence[tuple[int, int]],
                capacity_mw: float, islanded: Sequence[bool]) -> dict[tuple[int, int], float]:
    """Settled exchange ``P[(i, j)]`` (MW, ``i`` to ``j``; ``P[(j, i)] = -P[(i, j)]``).

    ``requests[(i, j)]`` is what ``i`` asks to export to ``j`` (negative: to import).
    """
    out: dict[tuple[int, int], float] = {}
    for i, j in ties:
        if islanded[i] or islanded[j]:
            p = 0.0
        else:
            p = 0.5 * (requests.get((i, j), 0.0) - requests.get((j, i), 0.0))
            p = float(np.clip(p, -capacity_mw, capacity_mw))
        out[(i, j)], out[(j, i)] = p, -p
    return out


def net_exports(settled: dict[tuple[int, int], float], n: int) -> np.ndarray:
    """Each microgrid's net export (MW): the sum of its settled exchanges."""
    out = np.zeros(n)
    for (i, _), p in settled.items():
        out[i] += p
    return out


class IslandingController:
    """The hysteresis of ``eq:island`` for one microgrid."""

    def __init__(self, tau_iso: float = 0.5, t_iso_min: int = 4) -> None:
        if not 0.0 <= tau_iso <= 1.0:
            raise ValueError(f"tau_iso must be in [0, 1], got {tau_iso}")
        if t_iso_min < 1:
            raise ValueError(f"T_iso_min must be >= 1, got {t_iso_min}")
        self.tau, self.t_min = tau_iso, t_iso_min
        self.reset()

    def reset(self) -> None:
        self.islanded, self.hold, self.duration = False, 0, 0

    def step(self, alpha: float) -> bool:
        """The islanding state for this step given the agent's signal ``alpha``."""
        if not self.islanded:
            if alpha > self.tau:
                self.islanded, self.hold, self.duration = True, self.t_min - 1, 1
        else:
            if self.hold > 0:
                self.hold -= 1
                self.duration += 1
            elif alpha > self.tau:
                self.duration += 1
            else:
                self.islanded, self.duration = False, 0
        return self.islanded


@dataclass
class Snapshot:
    """What the tracker records of one microgrid at one step."""

    step: int
    islanded: bool
    attack: bool
    cost: float            # $/h
    shed_mw: float
    vm_min: float
    vm_mean: float
    vm_max: float
    generation_mw: float
    load_mw: float
    export_mw: float
    losses_mw: float


@dataclass
class IslandingEvent:
    """One islanding event of ``mg`` from ``start`` to ``end`` (exclusive)."""

    mg: int
    start: int
    end: int | None = None
    attack_triggered: bool = False
    episode: int = 0
    pre: dict[int, Snapshot] = field(default_factory=dict)       # mg and neighbours
    during: dict[int, list[Snapshot]] = field(default_factory=dict)
    post: dict[int, Snapshot] = field(default_factory=dict)

    @property
    def duration(self) -> int:
        return (self.end if self.end is not None else self.start) - self.start


class IslandingEventTracker:
    """Follows the islanding state of every microgrid and records each event.

    Call :meth:`record` once per step with one :class:`Snapshot` per microgrid (in order),
    :meth:`close` at the end of an episode and :meth:`new_episode` before the next: events
    accumulate over episodes until :meth:`clear`.
    """

    def __init__(self, neighbours: Sequence[Sequence[int]], dt_h: float) -> None:
        self.neighbours = [list(n) for n in neighbours]
        self.dt_h = dt_h
        self.events: list[IslandingEvent] = []
        self._open: dict[int, IslandingEvent] = {}
        self._last: list[Snapshot] | None = None
        self.episode = -1

    def new_episode(self) -> None:
        """Start an episode: an event left open by an unfinished one is closed where it was
        last seen; step numbers restart."""
        for ev in self._open.values():
            ev.end = (ev.during[ev.mg][-1].step + 1) if ev.during.get(ev.mg) else ev.start
            self.events.append(ev)
        self._open.clear()
        self._last = None
        self.episode += 1

    def clear(self) -> None:
        """Forget every event (the statistics start again)."""
        self.events.clear()
        self._open.clear()
        self._last = None

    def record(self, snaps: Sequence[Snapshot]) -> None:
        for mg, snap in enumerate(snaps):
            group = [mg] + self.neighbours[mg]
            if snap.islanded and mg not in self._open:
                ev = IslandingEvent(mg=mg, start=snap.step, attack_triggered=snap.attack,
                                    episode=max(self.episode, 0))
                if self._last is not None:
                    ev.pre = {g: self._last[g] for g in group}
                ev.during = {g: [] for g in group}
                self._open[mg] = ev
            if mg in self._open:
                ev = self._open[mg]
                if snap.islanded:
                    for g in group:
                        ev.during[g].append(snaps[g])
                else:
                    ev.end = snap.step
                    ev.post = {g: snaps[g] for g in group}
                    self.events.append(ev)
                    del self._open[mg]
        self._last = list(snaps)

    def close(self, step: int) -> None:
        """End the open events (the episode ended while islanded)."""
        for ev in self._open.values():
            ev.end = step
            self.events.append(ev)
        self._open.clear()

    def statistics(self) -> dict:
        """The figures of ``tab:island_real`` over the events so far: closed ones, and those
        still open counted up to the last recorded step (``open_events`` says how many)."""
        still = []
        for e in self._open.values():
            last = e.during[e.mg][-1].step + 1 if e.during.get(e.mg) else e.start
            still.append(IslandingEvent(mg=e.mg, start=e.start, end=last,
                                        attack_triggered=e.attack_triggered, pre=e.pre,
                                        during=e.during, episode=e.episode))
        ev = self.events + still
        if not ev:
            # no event: counts are 0, per-event figures are undefined (NaN), so that averaging
            # them over runs never mixes a run without islanding in as "0-step events"
            nan = float("nan")
            return {"events": 0, "open_events": 0, "attack_triggered_fraction": nan,
                    "mean_duration": nan, "median_duration": nan, "shed_energy_mwh": 0.0,
                    "neighbour_co_island_rate": nan, "neighbour_vm_min": nan,
                    "neighbour_vm_min_mean": nan, "neighbour_cost_shift": nan}
        durations = np.array([e.duration for e in ev], float)
        shed = sum(s.shed_mw for e in ev for s in e.during.get(e.mg, [])) * self.dt_h
        co, pairs, vmins, shifts = 0, 0, [], []
        for e in ev:
            for g, snaps in e.during.items():
                if g == e.mg or not snaps:
                    continue
                pairs += 1
                co += any(s.islanded for s in snaps)
                vmins.append(min(s.vm_min for s in snaps))
                if g in e.pre:
                    shifts.append(np.mean([s.cost for s in snaps]) - e.pre[g].cost)
        return {"events": len(ev), "open_events": len(still),
                "attack_triggered_fraction": float(np.mean([e.attack_triggered for e in ev])),
                "mean_duration": float(durations.mean()),
                "median_duration": float(np.median(durations)),
                "shed_energy_mwh": float(shed),
                "neighbour_co_island_rate": float(co / pairs) if pairs else 0.0,
                "neighbour_vm_min": float(min(vmins)) if vmins else float("nan"),
                "neighbour_vm_min_mean": float(np.mean(vmins)) if vmins else float("nan"),
                "neighbour_cost_shift": float(np.mean(shifts)) if shifts else 0.0}
