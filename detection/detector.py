"""The multi-statistic voting detector of the paper, plus the model-based residual tests.

Tests (each a non-negative statistic with a threshold at a percentile of a clean calibration
buffer, default the 99th):

``magnitude``    ``||z - mu|| / ||mu||`` against the calibration mean ``mu``.
``mahalanobis``  ``mean(((z - mu) / s)^2)`` with the adaptive scale
                 ``s = max(sigma_hat, beta |mu|, sigma_min)`` (no channel can collapse to a
                 zero variance and blow the statistic up).
``autoencoder``  ``||u - f(u)||^2`` of a small torch autoencoder trained on every other
                 step of the calibration buffer, ``u = (z - mu) / s`` with its own ``mu``
                 and ``s``; its threshold is the split-conformal quantile of its errors on
                 the steps it did not see (:func:`conformal_quantile`); inference runs in
                 numpy on its weights.
``cusum``        ``S_t = max(0, S_{t-1} + g_t - k)`` of the standardised Mahalanobis
                 statistic ``g_t``: slow drifts accumulate. After an alarm the sum restarts
                 from 0 (Page's restart rule), so an attack that ends does not leave a memory
                 that keeps raising false alarms.
``chi2``         ``J = r'Wr`` of the WLS residual (supplied by the caller).
``kalman``       the Kalman filter's NIS (supplied by the caller).

The flag is ``votes >= tau_vote`` over the configured subset (default the paper's four, 2 of
4), or any vote of a ``solo`` test: a test that raises the alarm on its own, as a classical
bad-data detector does in an EMS (the environment makes the chi-squared residual test solo:
it is the test moving-target defence acts through, and a stealthy attack stays below every
other test, so a vote of two would never count what MTD exposes). The continuous score
``eta`` in [0, 1] is a *soft vote*: each test ``i`` fires with probability
``f_i = sigmoid(c * (log s_i - log thr_i) / (log thr_i - log med_i))``, ``c`` set so that
``f_i = 0.01`` at the calibration median and ``0.5`` at the threshold, and
``eta = P(a solo test fires or at least tau_vote of the others do)`` with independent soft
fires (a Poisson-binomial tail). It is ~0 on typical clean data, 0.5 where the vote is on the
edge and ~1 under a clear attack.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.special import expit
from scipy.stats import chi2 as chi2_law

from detection.errors import CalibrationError, MeasurementError
from detection.estimation import chi2_threshold

# the shortest clean buffer a detector is calibrated on (its thresholds are quantiles of it)
MIN_CALIBRATION_STEPS = 20

PAPER_TESTS = ("magnitude", "mahalanobis", "autoencoder", "cusum")
ALL_TESTS = PAPER_TESTS + ("chi2", "kalman")
_LOGIT_001 = float(np.log(99.0))      # sigmoid(-4.595) = 0.01
_THRESHOLD_FLOOR = 1e-12               # the soft vote's log needs a positive threshold


DECISION_FIELDS = ("tau_vote", "solo")   # how frozen votes combine: no recalibration needed


def _as_tuple(v):
    return tuple(v) if isinstance(v, list | tuple) else v


@dataclass
class DetectorConfig:
    """Detector settings; the defaults are the paper's (99th percentile, 2 of 4 votes)."""

    tests: tuple[str, ...] = PAPER_TESTS
    tau_vote: int = 2
    solo: tuple[str, ...] = ()           # tests whose vote alone raises the flag
    percentile: float = 99.0
    beta: float = 0.02
    sigma_min: float = 1e-3
    cusum_k: float = 0.5
    ae_hidden: tuple[int, int] = (64, 16)
    ae_epochs: int = 150
    ae_lr: float = 2e-3
    seed: int = 0

    def __post_init__(self) -> None:
        self.tests = tuple(self.tests)
        self.solo = tuple(self.solo)
        unknown = set(self.tests) - set(ALL_TESTS)
        if unknown:
            raise ValueError(f"unknown tests {sorted(unknown)}; known: {', '.join(ALL_TESTS)}")
        if set(self.solo) - set(self.tests):
            raise ValueError(f"solo tests {sorted(set(self.solo) - set(self.tests))} are not "
                             "among the configured tests")
        voting = len(self.tests) - len(self.solo)
        if voting and not 1 <= self.tau_vote <= voting:
            raise ValueError(f"tau_vote must be in [1, {voting}] (the tests that vote)")
        if not 50.0 <= self.percentile < 100.0:
            raise ValueError("percentile must be in [50, 100)")


@dataclass
class DetectorOutput:
    """One step's verdict: the flag, each test's vote and statistic, the score eta."""

    flag: bool
    votes: dict[str, bool]
    stats: dict[str, float]
    score: float
    n_votes: int = field(default=0)


class _NumpyAutoencoder:
    """Forward pass of the trained MLP autoencoder in numpy (tanh hidden layers)."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]]) -> None:
        self.weights = weights

    def __call__(self, u: np.ndarray) -> np.ndarray:
        h = u
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(self.weights):
            h = h @ w.T + b
            if i < last:
                h = np.tanh(h)
        return h


def train_autoencoder(U: np.ndarray, hidden: tuple[int, int], epochs: int, lr: float,
                      seed: int) -> _NumpyAutoencoder:
    """Train ``m -> h1 -> h2 -> h1 -> m`` (tanh) on rows of ``U`` with Adam, MSE loss."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    m = U.shape[1]
    h1, h2 = hidden
    # the layers' initial weights come from torch's global stream: seed it inside fork_rng so
    # that calibrating a detector never changes the caller's torch random state
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        layers = [torch.nn.Linear(m, h1), torch.nn.Tanh(), torch.nn.Linear(h1, h2),
                  torch.nn.Tanh(), torch.nn.Linear(h2, h1), torch.nn.Tanh(),
                  torch.nn.Linear(h1, m)]
    net = torch.nn.Sequential(*layers).double()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    data = torch.as_tensor(U, dtype=torch.float64)
    batch = min(64, data.shape[0])
    # one thread: these are 64-row batches through a few small layers, where torch's thread
    # pool costs more than it gives, and on a busy machine its spinning workers make every
    # tiny op a millisecond (measured: calibration 6 s alone, 330 s at a load of 5 on 2 cores)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(epochs):
            perm = torch.randperm(data.shape[0], generator=gen)
            for k in range(0, data.shape[0], batch):
                xb = data[perm[k:k + batch]]
                opt.zero_grad()
                loss = torch.mean((net(xb) - xb) ** 2)
                loss.backward()
                opt.step()
    finally:
        torch.set_num_threads(threads)
    lin = [mod for mod in net if isinstance(mod, torch.nn.Linear)]
    return _NumpyAutoencoder([(mod.weight.detach().numpy().copy(),
                               mod.bias.detach().numpy().copy()) for mod in lin])


def conformal_quantile(scores: np.ndarray, level: float) -> float:
    """The split-conformal threshold of held-out ``scores`` at ``level`` (e.g. 0.99): the
    ``ceil((n + 1) level)``-th smallest score. A fresh score exchangeable with them exceeds it
    with probability at most ``1 - level`` and at least ``1 - level - 1 / (n + 1)``. With
    ``n < level / (1 - level)`` scores that rank does not exist and the largest is returned
    (the rate is then about ``1 / (n + 1)``, above ``1 - level``)."""
    s = np.sort(np.asarray(scores, float).ravel())
    if s.size == 0:
        raise CalibrationError("no held-out scores to set a threshold on")
    k = int(np.ceil((s.size + 1) * level))
    return float(s[min(max(k, 1), s.size) - 1])


class MultiStatDetector:
    """Calibrate on clean data, then :meth:`step` every measurement vector."""

    def __init__(self, m: int, config: DetectorConfig | None = None) -> None:
        self.m = m
        self.config = config or DetectorConfig()
        self.calibrated = False
        self._cusum = 0.0

    # ------------------------------------------------------------------ calibration
    def calibrate(self, Z: np.ndarray, *, J: np.ndarray | None = None,
                  nis: np.ndarray | None = None,
                  chi2_dof: int | None = None) -> dict[str, float]:
        """Fit ``mu``, the adaptive scale, the autoencoder and every threshold on the clean
        buffer ``Z`` (rows are steps, in time order); ``J`` and ``nis`` are the WLS and
        Kalman statistics of the same steps when those tests are used. Returns thresholds.

        ``chi2_dof``: when the WLS model is exact, so that clean ``J`` follows ``chi2(dof)``
        (the environment's hot-start DC model), the residual test's threshold and median are
        that law's, not a buffer's: the false-alarm rate is then exactly ``1 - percentile``
        instead of a draw around it (the 99th point of 200 clean steps lies between the 2nd
        and 3rd largest, and gave 0.3-3.4 % false alarms per microgrid)."""
        cfg = self.config
        Z = np.asarray(Z, float)
        if Z.ndim != 2 or Z.shape[1] != self.m:
            raise CalibrationError(f"calibration buffer must be (N, {self.m}), got {Z.shape}")
        if Z.shape[0] < MIN_CALIBRATION_STEPS:
            raise CalibrationError(f"a calibration buffer of {Z.shape[0]} steps is too short "
                                   f"(>= {MIN_CALIBRATION_STEPS}; the paper uses 200-280)")
        if not np.all(np.isfinite(Z)):
            raise CalibrationError("calibration buffer contains NaN or Inf")
        for name, arr in (("chi2", J), ("kalman", nis)):
            if name in cfg.tests and arr is None:
                raise CalibrationError(f"the '{name}' test is configured: pass its statistics")
        # mu and the scale come from the whole buffer; the statistics that set the thresholds
        # are out of sample: two interleaved folds, each scored by the mu and scale fitted on
        # the other. The autoencoder is split-conformal: the one deployed is trained on the even
        # steps and its threshold is the conformal quantile of its errors on the odd ones, which
        # it never saw, so a fresh clean step exceeds it with probability ~(1 - percentile)
        # (thresholding an autoencoder on its training error made it fire on ~1/4 of fresh
        # clean steps; on fold models trained on half the buffer while the deployed one saw all
        # of it, on 0.14 % against a nominal 1 %: it generalised better than its calibration)
        self._fit(Z, seed=cfg.seed, autoencoder=False)
        folds = [np.arange(0, Z.shape[0], 2), np.arange(1, Z.shape[0], 2)]
        oof = {k: np.empty(Z.shape[0]) for k in ("magnitude", "mahalanobis")}
        for f, other in ((folds[0], folds[1]), (folds[1], folds[0])):
            part = MultiStatDetector(self.m, cfg)
            part._fit(Z[other], seed=cfg.seed + 1, autoencoder=False)
            for k, v in part._raw(Z[f]).items():
                oof[k][f] = v
        stats: dict[str, np.ndarray] = dict(oof)
        held_out: np.ndarray | None = None
        if "autoencoder" in cfg.tests:
            self._fit_autoencoder(Z[folds[0]], seed=cfg.seed)
            held_out = self._ae_error(Z[folds[1]])
        self.maha_mean = float(oof["mahalanobis"].mean())
        self.maha_std = float(max(oof["mahalanobis"].std(), 1e-12))
        g = (oof["mahalanobis"] - self.maha_mean) / self.maha_std
        cus = self._cusum_series(g, threshold=None)
        # run-time CUSUM restarts after an alarm: recompute the series with that rule at the
        # first threshold, then take its percentile (one fixed-point step)
        first = float(np.percentile(cus, cfg.percentile))
        stats["cusum"] = self._cusum_series(g, threshold=first)
        if J is not None:
            stats["chi2"] = np.asarray(J, float)
        if nis is not None:
            stats["kalman"] = np.asarray(nis, float)
        self.thresholds, self.medians = {}, {}
        for name, vals in stats.items():
            self.thresholds[name] = float(np.percentile(vals, cfg.percentile))
            self.medians[name] = float(np.median(vals))
        if chi2_dof is not None and "chi2" in stats:
            if not (isinstance(chi2_dof, int | np.integer) and chi2_dof >= 1):
                raise CalibrationError(f"chi2_dof must be a positive integer, got {chi2_dof!r}")
            self.thresholds["chi2"] = chi2_threshold(int(chi2_dof),
                                                     1.0 - cfg.percentile / 100.0)
            self.medians["chi2"] = float(chi2_law.median(int(chi2_dof)))
        if held_out is not None:
            self.thresholds["autoencoder"] = conformal_quantile(held_out, cfg.percentile / 100)
            self.medians["autoencoder"] = float(np.median(held_out))
        self._cusum = 0.0
        self.calibrated = True
        return dict(self.thresholds)

    def _fit(self, Z: np.ndarray, seed: int, autoencoder: bool = True) -> None:
        """mu, the adaptive scale and (if configured and asked) the autoencoder from ``Z``."""
        cfg = self.config
        self.mu = Z.mean(axis=0)
        sigma_hat = Z.std(axis=0, ddof=1)
        self.scale = np.maximum.reduce([sigma_hat, cfg.beta * np.abs(self.mu),
                                        np.full(self.m, cfg.sigma_min)])
        self.mu_norm = max(float(np.linalg.norm(self.mu)), 1e-12)
        if autoencoder and "autoencoder" in cfg.tests:
            self._fit_autoencoder(Z, seed)

    def _fit_autoencoder(self, Z: np.ndarray, seed: int) -> None:
        """The autoencoder and its own standardisation, both from the rows of ``Z`` only (its
        held-out errors are then exchangeable with a fresh step's)."""
        cfg = self.config
        self.ae_mu = Z.mean(axis=0)
        sigma_hat = Z.std(axis=0, ddof=1) if Z.shape[0] > 1 else np.zeros(self.m)
        self.ae_scale = np.maximum.reduce([sigma_hat, cfg.beta * np.abs(self.ae_mu),
                                           np.full(self.m, cfg.sigma_min)])
        self.ae = train_autoencoder((Z - self.ae_mu) / self.ae_scale, cfg.ae_hidden,
                                    cfg.ae_epochs, cfg.ae_lr, seed)

    def _ae_error(self, Z: np.ndarray) -> np.ndarray:
        """``||u - f(u)||^2`` per row of ``Z``, ``u`` standardised as the autoencoder was."""
        U = (Z - self.ae_mu) / self.ae_scale
        return np.sum((U - self.ae(U)) ** 2, axis=1)

    def _raw(self, Z: np.ndarray) -> dict[str, np.ndarray]:
        """Memoryless statistics of the rows of ``Z`` under the current fit."""
        U = (Z - self.mu) / self.scale
        out = {"magnitude": np.linalg.norm(Z - self.mu, axis=1) / self.mu_norm,
               "mahalanobis": np.mean(U ** 2, axis=1)}
        if getattr(self, "ae", None) is not None:
            out["autoencoder"] = self._ae_error(Z)
        return out

    def _cusum_series(self, g: np.ndarray, threshold: float | None) -> np.ndarray:
        s, out = 0.0, np.empty(g.size)
        for t, gt in enumerate(g):
            if threshold is not None and s > threshold:
                s = 0.0
            s = max(0.0, s + gt - self.config.cusum_k)
            out[t] = s
        return out

    # ------------------------------------------------------------------ detection
    def reset(self) -> None:
        """Forget the CUSUM memory (a new episode)."""
        self._cusum = 0.0

    def statistics(self, z: np.ndarray, *, J: float | None = None,
                   nis: float | None = None) -> dict[str, float]:
        """Every configured test's statistic for ``z`` (advances the CUSUM)."""
        if not self.calibrated:
            raise CalibrationError("the detector is not calibrated: run calibrate() first")
        z = np.asarray(z, float)
        if z.shape != (self.m,):
            raise MeasurementError(f"measurement vector has shape {z.shape}, expected "
                                   f"({self.m},)")
        if not np.all(np.isfinite(z)):
            raise MeasurementError(f"{int(np.sum(~np.isfinite(z)))} non-finite channel(s)")
        cfg = self.config
        u = (z - self.mu) / self.scale
        maha = float(np.mean(u * u))
        if self._cusum > self.thresholds["cusum"]:
            self._cusum = 0.0                       # restart after an alarm
        self._cusum = max(0.0, self._cusum + (maha - self.maha_mean) / self.maha_std
                          - cfg.cusum_k)
        out = {"magnitude": float(np.linalg.norm(z - self.mu)) / self.mu_norm,
               "mahalanobis": maha, "cusum": self._cusum}
        if "autoencoder" in cfg.tests:
            out["autoencoder"] = float(self._ae_error(z[None, :])[0])
        for name, val in (("chi2", J), ("kalman", nis)):
            if name in cfg.tests:
                if val is None:
                    raise ValueError(f"the '{name}' test is configured: pass its statistic")
                out[name] = float(val)
        return out

    def step(self, z: np.ndarray, *, J: float | None = None,
             nis: float | None = None) -> DetectorOutput:
        """Vote on ``z``: the flag, each test's vote and statistic, the score ``eta``."""
        stats = self.statistics(z, J=J, nis=nis)
        cfg = self.config
        votes = {t: bool(stats[t] > self.thresholds[t]) for t in cfg.tests}
        n = sum(votes.values())
        voting = sum(v for t, v in votes.items() if t not in cfg.solo)
        has_voters = len(cfg.tests) > len(cfg.solo)
        flag = any(votes[t] for t in cfg.solo) or (has_voters and voting >= cfg.tau_vote)
        return DetectorOutput(flag=bool(flag), votes=votes, stats=stats,
                              score=self.score(stats), n_votes=n)

    def score(self, stats: dict[str, float]) -> float:
        """The soft-vote score ``eta`` in [0, 1] (see the module docstring): every test's
        probability in one vectorised call on constants cached per calibration, the
        Poisson-binomial tail over the voting tests in plain floats."""
        tests, solo, log_thr, width = self._score_constants()
        s = np.maximum(np.array([stats[t] for t in tests], float), 1e-300)
        probs = expit(_LOGIT_001 * (np.log(s) - log_thr) / width).tolist()
        quiet_solo = 1.0
        voting = []
        for p, is_solo in zip(probs, solo):
            if is_solo:
                quiet_solo *= 1.0 - p
            else:
                voting.append(p)
        # Poisson-binomial: P(N >= tau) by dynamic programming over the voting tests
        dist = [1.0] + [0.0] * len(voting)
        for p in voting:
            q = 1.0 - p
            for k in range(len(dist) - 1, 0, -1):
                dist[k] = dist[k] * q + dist[k - 1] * p
            dist[0] *= q
        vote = float(sum(dist[self.config.tau_vote:])) if voting else 0.0
        return min(max(1.0 - quiet_solo * (1.0 - vote), 0.0), 1.0)

    def _score_constants(self) -> tuple:
        """``(tests, solo flags, log thresholds, widths)`` of :meth:`score`, recomputed
        whenever the thresholds, medians or tests change."""
        cfg = self.config
        key = (cfg.tests, cfg.solo, tuple(self.thresholds[t] for t in cfg.tests),
               tuple(self.medians[t] for t in cfg.tests))
        cached = self.__dict__.get("_score_cache")
        if cached is not None and cached[0] == key:
            return cached[1]
        # a threshold of 0 (a CUSUM that stayed at 0 on >= 99 % of the clean steps: any
        # positive sum votes) is floored so that its soft vote matches the hard one
        thr = np.maximum([self.thresholds[t] for t in cfg.tests], _THRESHOLD_FLOOR)
        med = np.array([self.medians[t] for t in cfg.tests], float)
        width = np.array([np.log(t / m) if t > m > 0 else 1.0 for t, m in zip(thr, med)])
        out = (cfg.tests, tuple(t in cfg.solo for t in cfg.tests), np.log(thr), width)
        self.__dict__["_score_cache"] = (key, out)
        return out

    def _score_reference(self, stats: dict[str, float]) -> float:
        """:meth:`score` test by test (the reference it is tested against)."""
        cfg = self.config
        probs, quiet_solo = [], 1.0
        for t in cfg.tests:
            thr, med = max(self.thresholds[t], _THRESHOLD_FLOOR), self.medians[t]
            s = max(stats[t], 1e-300)
            width = np.log(thr / med) if thr > med > 0 else 1.0
            p = float(expit(_LOGIT_001 * (np.log(s) - np.log(thr)) / width))
            if t in cfg.solo:
                quiet_solo *= 1.0 - p
            else:
                probs.append(p)
        dist = np.zeros(len(probs) + 1)
        dist[0] = 1.0
        for p in probs:
            dist[1:] = dist[1:] * (1 - p) + dist[:-1] * p
            dist[0] *= 1 - p
        vote = float(dist[cfg.tau_vote:].sum()) if probs else 0.0
        return float(np.clip(1.0 - quiet_solo * (1.0 - vote), 0.0, 1.0))

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Everything calibration produced, as plain lists (JSON-serialisable)."""
        if not self.calibrated:
            raise CalibrationError("nothing to save: the detector is not calibrated")
        d = {"m": self.m, "config": asdict(self.config), "mu": self.mu.tolist(),
             "scale": self.scale.tolist(), "mu_norm": self.mu_norm,
             "maha_mean": self.maha_mean, "maha_std": self.maha_std,
             "thresholds": self.thresholds, "medians": self.medians, "cusum": self._cusum}
        if getattr(self, "ae", None) is not None:
            d["ae"] = [[w.tolist(), b.tolist()] for w, b in self.ae.weights]
            d["ae_mu"], d["ae_scale"] = self.ae_mu.tolist(), self.ae_scale.tolist()
        return d

    @classmethod
    def from_state_dict(cls, d: dict, config: DetectorConfig | None = None) -> MultiStatDetector:
        """The detector ``state_dict`` saved. With ``config``, its decision rule (``tau_vote``,
        ``solo``: how the frozen tests' votes combine, which needs no recalibration) replaces
        the saved one; every other field must equal the calibrated one (a different percentile
        or test set needs a new calibration, so it is refused rather than silently ignored)."""
        cfg = dict(d["config"])
        cfg["tests"] = tuple(cfg["tests"])
        cfg["solo"] = tuple(cfg.get("solo", ()))
        cfg["ae_hidden"] = tuple(cfg["ae_hidden"])
        if config is not None:
            want = asdict(config)
            differ = sorted(k for k in cfg if k not in DECISION_FIELDS
                            and _as_tuple(want.get(k)) != _as_tuple(cfg[k]))
            if differ:
                raise CalibrationError(
                    f"the calibration was made with other detector settings ({', '.join(differ)}"
                    "): recalibrate; only the decision rule (tau_vote, solo) can change")
            cfg.update({k: _as_tuple(want[k]) if k == "solo" else want[k]
                        for k in DECISION_FIELDS})
        det = cls(int(d["m"]), DetectorConfig(**cfg))
        det.mu, det.scale = np.array(d["mu"]), np.array(d["scale"])
        det.mu_norm, det.maha_mean, det.maha_std = d["mu_norm"], d["maha_mean"], d["maha_std"]
        det.thresholds, det.medians = dict(d["thresholds"]), dict(d["medians"])
        det._cusum = float(d["cusum"])
        if "ae" in d:
            det.ae = _NumpyAutoencoder([(np.array(w), np.array(b)) for w, b in d["ae"]])
            # a state saved before the autoencoder had its own standardisation used the
            # detector's
            det.ae_mu = np.array(d.get("ae_mu", d["mu"]))
            det.ae_scale = np.array(d.get("ae_scale", d["scale"]))
        det.calibrated = True
        return det

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.state_dict()))

    @classmethod
    def load(cls, path: str | Path) -> MultiStatDetector:
        return cls.from_state_dict(json.loads(Path(path).read_text()))
