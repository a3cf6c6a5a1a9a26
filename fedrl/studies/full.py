"""The whole set of the paper's studies, as one plan: every study on each preset, at the
settings of RESULTS.md, over one run store (``brfed study all``).

The plan goes preset by preset (the 30-bus tables are ready before the 118-bus runs start)
and, within a preset, in the order RESULTS.md gives the 30-bus studies. Runs shared between studies
(the FL runs are fl-vs-local's, islanding's, detection's, aggregation's, privacy's and
sensitivity's) appear once in :func:`runs_of`; the Byzantine study trains shorter runs of its
own (``byzantine_rounds``, 20 in RESULTS.md). Each part writes ``OUT/<preset>/<study>/``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from fedrl.studies.paper import (
    Settings,
    plan,
    probed_keys,
    run_transfers,
    transfer_path,
    unique_configs,
)
from fedrl.studies.runs import RunStore
from fedrl.train.config import TrainConfig

# RESULTS.md's order of the studies within a preset
FULL_SET = ("fl-vs-local", "islanding", "detection", "aggregation", "byzantine", "privacy",
            "sensitivity")

# microgrids per cluster: both presets are clusters of four (gridopt.microgrid.preset)
MGS_PER_CLUSTER = 4
# seconds a training round takes over two env workers on the 2-core build machine, idle
# (benchmarks/results/bench_train.json, `bench_train.py --speed-only`: R = 100 in 238 s on
# ieee30 and 369 s on ieee118): the dry run's estimate, not a promise on other machines
SECONDS_PER_ROUND = {"ieee30": 2.4, "ieee118": 3.7}


@dataclass(frozen=True)
class Part:
    """One study on one preset, at its settings."""

    study: str
    preset: str
    settings: Settings

    @property
    def name(self) -> str:
        return f"{self.study} {self.preset}"


def full_set(s: Settings, *, byzantine_rounds: int = 20,
             byzantine_episodes: int = 6) -> list[Part]:
    """The parts of the whole set, in the order they run: ``s`` for every study but the
    Byzantine one, which trains ``byzantine_rounds`` and evaluates ``byzantine_episodes``."""
    if byzantine_rounds < 1 or byzantine_episodes < 1:
        raise ValueError("byzantine_rounds and byzantine_episodes must be >= 1")
    parts = []
    for preset in s.presets:
        one = replace(s, presets=(preset,))
        for study in FULL_SET:
            st = one if study != "byzantine" else replace(
                one, rounds=byzantine_rounds, episodes=byzantine_episodes)
            parts.append(Part(study, preset, st))
    return parts


def runs_of(parts: list[Part]) -> list[TrainConfig]:
    """Every training run the parts need, each once, in the order the parts first need it."""
    return unique_configs([c for part in parts for c in plan(part.study, part.settings)])


def probed_of(parts: list[Part]) -> set[str]:
    """The keys of the runs that train with the aggregation probe (the Byzantine parts')."""
    return set().union(*(probed_keys(p.study, p.settings) for p in parts))


def pending_transfers(store: RunStore, parts: list[Part]) -> dict[str, int]:
    """Per preset, the head-training rounds of the cross-MG transfers not made yet: those
    not cached beside a finished Non-FL run, and all of a run not trained yet (its MGs'
    every ordered pair)."""
    out: dict[str, int] = {}
    for part in parts:
        s = part.settings
        if part.study != "fl-vs-local" or s.transfer_rounds <= 0:
            continue
        n = 0
        for seed in range(s.seeds):
            cfg = s.config(part.preset, seed, mode="local")
            if not store.is_finished(cfg):
                n += MGS_PER_CLUSTER ** 2
                continue
            n += sum(not transfer_path(store.folder(cfg).root, i, j, s).exists()
                     for _, i, j in run_transfers(store, cfg))
        out[part.preset] = out.get(part.preset, 0) + n * s.transfer_rounds
    return out


def estimate_s(runs: list[TrainConfig], transfer_rounds: dict[str, int], *,
               k_steps: int = 48) -> float:
    """Training time of ``runs`` (the unfinished ones) and of ``transfer_rounds[preset]``
    head-training rounds of cross-MG transfers, at :data:`SECONDS_PER_ROUND` scaled from the
    paper's 48 steps an episode to ``k_steps``; evaluations are not included."""
    rounds = {p: 0 for p in SECONDS_PER_ROUND}
    for c in runs:
        rounds[c.preset] += c.rounds
    for p, n in transfer_rounds.items():
        rounds[p] += n
    return float(sum(n * SECONDS_PER_ROUND[p] for p, n in rounds.items()) * k_steps / 48)
