"""Byzantine clients: update-level attacks that wrap an honest update, and a training hook.

Update-level attacks (:data:`ATTACKS`), each ``attack(update, honest, rng, **params)`` where
``update`` is the client's own honest update and ``honest`` the stack of the honest clients'
updates of the round (the omniscient attacker of the literature):

``scaled``       ``lambda * u`` (default ``lambda = -10``: a boosted, reversed update).
``gaussian``     ``N(0, sigma^2 I)`` noise in place of the update (default ``sigma`` ten times
                 the honest updates' RMS entry).
``sign_flip``    ``-u``.
``alie``         "a little is enough" (Baruch et al. 2019): ``mu - z sigma`` per coordinate
                 over the honest updates, ``z`` from their formula
                 ``Phi^-1((M - s) / M)``, ``s = floor(M/2 + 1) - f``; it is 0 for M = 4,
                 f = 1 (the attack would be the honest mean), so ``z`` is at least 1.
``ipm``          inner-product manipulation (Xie et al. 2020): ``-epsilon * mean(honest)``.
``score_lying``  a sign-flipped update that claims the best reward and a quality of 1
                 (:meth:`ByzantineClient.report` does the lying).

``label_flip`` is training-level: the client trains on negated rewards
(:func:`flip_rewards`, for the trainer to call on its rollouts); its upload is then honest in
form. :class:`ByzantineSchedule` says which clients attack, from which round, with what.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import norm

from fedrl.federation.aggregation import ClientReport


def scaled(update: np.ndarray, honest: np.ndarray, rng: np.random.Generator, *,
           lam: float = -10.0) -> np.ndarray:
    return lam * update


def gaussian(update: np.ndarray, honest: np.ndarray, rng: np.random.Generator, *,
             sigma: float | None = None) -> np.ndarray:
    if sigma is None:
        sigma = 10.0 * float(np.sqrt(np.mean(honest ** 2)))
    return rng.normal(scale=sigma, size=update.shape)


def sign_flip(update: np.ndarray, honest: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return -update


def alie_z(m: int, f: int) -> float:
    """Baruch et al.'s ``z_max``, floored at 1."""
    s = int(np.floor(m / 2 + 1)) - f
    z = float(norm.ppf((m - s) / m)) if 0 < (m - s) / m < 1 else 0.0
    return max(z, 1.0)


def alie(update: np.ndarray, honest: np.ndarray, rng: np.random.Generator, *,
         z: float | None = None, f: int = 1) -> np.ndarray:
    m = honest.shape[0] + f
    z = alie_z(m, f) if z is None else z
    return honest.mean(axis=0) - z * honest.std(axis=0)


def ipm(update: np.ndarray, honest: np.ndarray, rng: np.random.Generator, *,
        epsilon: float = 0.5) -> np.ndarray:
    return -epsilon * honest.mean(axis=0)


def score_lying(update: np.ndarray, honest: np.ndarray, rng: np.random.Generator
                ) -> np.ndarray:
    return -update


ATTACKS = {"scaled": scaled, "gaussian": gaussian, "sign_flip": sign_flip, "alie": alie,
           "ipm": ipm, "score_lying": score_lying}
TRAINING_ATTACKS = ("label_flip",)


def flip_rewards(rewards: np.ndarray) -> np.ndarray:
    """The gradient-label-flip hook: a poisoned client learns from negated rewards."""
    return -np.asarray(rewards)


@dataclass
class ByzantineClient:
    """One attacking client: which attack, with which parameters, from which round."""

    client: int
    attack: str
    start_round: int = 0
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.attack not in ATTACKS and self.attack not in TRAINING_ATTACKS:
            raise ValueError(f"unknown Byzantine attack {self.attack!r}; known: "
                             f"{', '.join(list(ATTACKS) + list(TRAINING_ATTACKS))}")

    def active(self, round_: int) -> bool:
        return round_ >= self.start_round

    @property
    def update_level(self) -> bool:
        return self.attack in ATTACKS

    def corrupt(self, update: np.ndarray, honest: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
        """The poisoned upload (the honest one for training-level attacks)."""
        if not self.update_level:
            return update
        out = ATTACKS[self.attack](np.asarray(update, float), np.asarray(honest, float), rng,
                                   **self.params)
        return out.astype(np.asarray(update).dtype, copy=False)

    def report(self, own: ClientReport, honest: Sequence[ClientReport]) -> ClientReport:
        """Score-lying claims the best honest reward and a perfect quality."""
        if self.attack != "score_lying":
            return own
        best = max((r.reward for r in honest), default=own.reward)
        return ClientReport(reward=best, quality=1.0, n_samples=own.n_samples)


@dataclass
class ByzantineSchedule:
    """Which clients attack, when and how (seeded through the round's generator)."""

    clients: list[ByzantineClient] = field(default_factory=list)

    @classmethod
    def single(cls, client: int, attack: str, start_round: int = 0,
               **params: float) -> ByzantineSchedule:
        return cls([ByzantineClient(client, attack, start_round, dict(params))])

    def attacker(self, client: int, round_: int) -> ByzantineClient | None:
        for c in self.clients:
            if c.client == client and c.active(round_):
                return c
        return None

    def apply(self, updates: np.ndarray, reports: Sequence[ClientReport], round_: int,
              rng: np.random.Generator) -> tuple[np.ndarray, list[ClientReport], list[int]]:
        """Replace the active attackers' uploads and reports; returns who attacked."""
        updates = np.array(updates, copy=True)
        reports = list(reports)
        byz = [c.client for c in self.clients if c.active(round_)]
        honest_idx = [i for i in range(len(reports)) if i not in byz]
        honest = updates[honest_idx]
        honest_reports = [reports[i] for i in honest_idx]
        for c in self.clients:
            if c.active(round_):
                updates[c.client] = c.corrupt(updates[c.client], honest, rng)
                reports[c.client] = c.report(reports[c.client], honest_reports)
        return updates, reports, byz
