"""The residual audit: how much a D-FACTS perturbation exposes a stealthy attack.

For a case, the defender's D-FACTS configuration and what the attacker knows, the audit
reports

* the principal angles between ``Col(W^1/2 H_att)`` (the attacker's model) and
  ``Col(W^1/2 H')`` (the defender's), ascending, in degrees;
* the residual rise of the attack, ``lambda = ||(I - P_H') W^1/2 c||^2``: under Gaussian noise
  the chi-squared statistic ``J`` is then non-central ``chi2(m - n, lambda)`` (exact for the DC
  model; for AC ``lambda`` is the WLS objective of the noise-free attacked measurements, and
  the law holds to first order in the noise), and
  ``lambda >= ||W^1/2 c||^2 sin^2(theta_min)`` for any ``c`` in the attacker's column space —
  the worst case;
* the chi-squared test's detection probability from ``scipy.stats.ncx2`` and, beside it, a
  Monte Carlo estimate that runs the actual WLS estimator on noisy attacked measurements.

Knowledge ``lag:K`` needs the configurations before the current one: the audit draws them as a
seeded MTD schedule on the same D-FACTS lines, each step's change uniform in
``[-|dx_l|, |dx_l|]`` (the current step is the given perturbation).

Attacks: ``sparse`` and ``stealthy`` (random angle shifts ``a`` on the attacker's model) as in
:mod:`detection.attacks`, and ``load`` (DC only): the environment's load-level attack
(:class:`~detection.attacks.LoadLevelAttack`) at a given ``tau`` — every load ``tau`` higher
(negative: lower) and ``tie_mw`` more export at ``tie_bus``, balanced at the reference bus, on
the attacker's model: a deterministic vector, so the theory is one ncx2 evaluation.
Meters: one ``sigma`` for every channel, or (DC) ``accuracy`` of each channel's nominal reading
with a ``floor``, as the environment's meters.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import scipy.linalg as sla
from scipy.stats import chi2, ncx2

from detection.attacks import ConfigHistory, Knowledge, SparseAttack, StealthyAttack
from detection.estimation import ACStateEstimator, DCStateEstimator, chi2_threshold
from detection.meter import Meter
from gridopt import ACMeasurementModel, ACPowerFlow, Case, Network, idx, run_dc_pf
from gridopt.mtd import InjectionResponse, reading_sigma

ZERO_ANGLE_DEG = 1e-6


def principal_angles_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Principal angles between ``Col(A)`` and ``Col(B)``, ascending, in degrees."""
    return np.sort(np.rad2deg(sla.subspace_angles(A, B)))


def residual_rise(basis: np.ndarray, cw: np.ndarray) -> float:
    """``||(I - Q Q') cw||^2`` for an orthonormal basis ``Q`` of the defender's column space."""
    out = cw - basis @ (basis.T @ cw)
    return float(out @ out)


def detection_probability(lam: float | np.ndarray, dof: int, threshold: float) -> np.ndarray:
    """``P(J > threshold)`` with ``J ~ chi2(dof, lam)`` (central where ``lam == 0``)."""
    lam = np.asarray(lam, float)
    central = chi2.sf(threshold, dof)
    with np.errstate(invalid="ignore"):
        nc = ncx2.sf(threshold, dof, np.maximum(lam, 1e-300))
    return np.where(lam > 0, nc, central)


def _history(net: Network, dfacts: Mapping[int, float], knowledge: Knowledge,
             rng: np.random.Generator) -> ConfigHistory:
    x_now = net.reactances(dict(dfacts))
    hist = ConfigHistory(net.x0, maxlen=max(64, knowledge.lag + 2))
    if knowledge.mode == "lag":
        rows = list(dfacts)
        bound = np.abs(np.array([dfacts[r] for r in rows], float))
        for _ in range(knowledge.lag):
            hist.push(net.reactances(dict(zip(rows, rng.uniform(-bound, bound)))))
    hist.push(x_now)
    return hist


def run_audit(case: Case, *, dfacts: Mapping[int, float] | None = None,
              attack: str = "stealthy", knowledge: str | Knowledge = "base",
              model: str = "dc", alpha: float = 0.01, trials: int = 2000, seed: int = 0,
              sigma: float | np.ndarray | None = None, scale: float = 0.02,
              rho: float = 0.1, targets: list[int] | None = None, tau: float = 0.1,
              tie_bus: int | None = None, tie_mw: float = 0.0,
              accuracy: float | None = None, floor: float = 0.002) -> dict:
    """Run the audit; ``dfacts`` maps 0-based case branch rows to ``dx / x0``.

    Returns a JSON-ready dict (see the README for its keys).
    """
    if attack not in ("none", "sparse", "stealthy", "load"):
        raise ValueError(f"attack must be none, sparse, stealthy or load, got {attack!r}")
    if attack == "load" and model != "dc":
        raise ValueError("the load attack is defined on the DC model")
    if accuracy is not None and (model != "dc" or sigma is not None):  # noqa: SIM102
        raise ValueError("accuracy sets DC meters' sigma: not with model ac or sigma")
    if trials < 1:
        raise ValueError("trials must be >= 1")
    know = knowledge if isinstance(knowledge, Knowledge) else Knowledge.parse(knowledge)
    rng = np.random.default_rng(seed)
    net = Network(case)
    dfacts = dict(dfacts or {})
    hist = _history(net, dfacts, know, rng)
    x_def, x_att = hist.current, know.reactances(hist)
    default_sigma = 0.01 if model == "dc" else None
    if accuracy is not None:
        from gridopt import MeasurementSet
        sigma = reading_sigma(net, MeasurementSet.dc_default(net), accuracy, floor)
    meter = Meter(net, model=model, sigma=default_sigma if sigma is None else sigma, x=x_def)
    target_idx = None
    if targets:
        target_idx = tuple(int(i) for i in case.bus_index(targets))
    stealthy = StealthyAttack(know, scale=scale, targets=target_idx)
    sparse = SparseAttack(rho=rho)
    w = 1.0 / meter.sigma
    thr = chi2_threshold(meter.m - meter.n, alpha)
    dof = meter.m - meter.n

    if model == "dc":
        est = DCStateEstimator(meter, x_def)
        theta = np.deg2rad(run_dc_pf(net, x=x_def).va_deg)
        z_true = meter.true_values(theta)
        H_def = est.H
        H_att = meter.model.H(x_att).toarray()
    else:
        est = ACStateEstimator(meter)
        pf = run_ac_pf_at(net, x_def)
        v = pf.v
        z_true = meter.true_values(v)
        att_model = ACMeasurementModel(net, meter.channels, x_att)
        H_def = meter.model.jacobian(v).toarray()
        H_att = att_model.jacobian(v).toarray()
        x_true = meter.model.state_from_voltage(v)
    if attack == "load":
        pd = case.bus[:, idx.PD] / case.base_mva
        dp = -tau * np.maximum(pd, 0.0)
        if tie_bus is not None:
            dp[case.bus_index([tie_bus])[0]] -= tie_mw / case.base_mva
        load_c = InjectionResponse(meter.model).vector(dp, x_att)
    Hd_w, Ha_w = H_def * w[:, None], H_att * w[:, None]
    basis = sla.orth(Hd_w)
    angles = principal_angles_deg(Ha_w, Hd_w)

    lam = np.zeros(trials)
    energy = np.zeros(trials)
    J = np.zeros(trials)
    converged = 0
    for t in range(trials):
        if attack == "none":
            c = np.zeros(meter.m)
        elif attack == "sparse":
            c = sparse.vector(z_true, meter.sigma, rng)
        elif attack == "load":
            c = load_c
        elif model == "dc":
            c = stealthy.dc_vector(H_att, meter.model.nonref, net.n_bus, rng)
        else:
            c = stealthy.ac_vector(att_model, v, rng, est.va_ref)
        cw = c * w
        energy[t] = float(cw @ cw)
        z = z_true + rng.normal(size=meter.m) * meter.sigma + c
        if model == "dc":
            lam[t] = residual_rise(basis, cw)
            e = est.estimate(z)
        else:
            # AC: the non-centrality is the noise-free residual of the attacked measurements
            # (their squared distance to the defender's measurement manifold); the projection
            # at the true point would miss that h(x + dx) - h(x) bends with the manifold
            lam[t] = est.estimate(z_true + c, x0=x_true).J if attack != "none" else 0.0
            e = est.estimate(z, x0=x_true)
        converged += int(e.converged)
        J[t] = e.J
    flags = thr < J
    theory = detection_probability(lam, dof, thr)
    mc = float(flags.mean())
    sin2 = float(np.sin(np.deg2rad(angles[0])) ** 2) if angles.size else 0.0
    worst_lam = float(np.mean(energy) * sin2)
    out = {
        "case": case.name, "model": model, "attack": attack, "knowledge": str(know),
        "dfacts": {str(r + 1): float(v) for r, v in dfacts.items()}, "alpha": alpha,
        "m": meter.m, "n": meter.n, "dof": dof, "threshold": thr,
        "principal_angles_deg": [float(a) for a in angles],
        "zero_angles": int(np.sum(angles < ZERO_ANGLE_DEG)),
        "residual_rise": {"mean": float(lam.mean()), "median": float(np.median(lam)),
                          "min": float(lam.min()), "max": float(lam.max())},
        "attack_energy": float(np.mean(energy)),
        "detection_probability": {"theory": float(np.mean(theory)), "monte_carlo": mc,
                                  "monte_carlo_stderr": float(np.sqrt(mc * (1 - mc) / trials))},
        "worst_case": {"lambda": worst_lam,
                       "detection_probability": float(detection_probability(worst_lam, dof,
                                                                            thr))},
        "mean_J": float(J.mean()), "trials": trials, "seed": seed,
        "sigma": {"min": float(meter.sigma.min()), "max": float(meter.sigma.max()),
                  "accuracy": accuracy},
        "estimator_converged": converged,
    }
    if attack == "none":
        out["false_alarm_rate"] = {"theory": float(chi2.sf(thr, dof)), "monte_carlo": mc}
    return out


def run_ac_pf_at(net: Network, x: np.ndarray):
    """The AC operating point of the case with reactances ``x`` (the defender's current)."""
    res = ACPowerFlow(net).solve(x=x, tol=1e-10, max_iter=30)
    if not res.converged:
        raise RuntimeError(f"the AC power flow at this D-FACTS configuration did not converge "
                           f"(mismatch {res.mismatch:.2e})")
    return res


__all__ = ["detection_probability", "principal_angles_deg", "residual_rise", "run_audit"]
