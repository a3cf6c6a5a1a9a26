"""The multi-statistic voting detector and the detection metrics."""

from __future__ import annotations

import numpy as np
import pytest

from detection import (
    CalibrationError,
    DCStateEstimator,
    DetectorConfig,
    Knowledge,
    MeasurementError,
    Meter,
    MultiStatDetector,
    SparseAttack,
    StealthyAttack,
    detection_metrics,
)
from gridopt import Network, load_case, run_dc_pf


@pytest.fixture(scope="module")
def stream():
    """Clean DC measurements of case30 over a load profile, and the estimator."""
    rng = np.random.default_rng(0)
    net = Network(load_case("case30"))
    meter = Meter(net, model="dc", sigma=0.01)
    est = DCStateEstimator(meter)
    pd0 = net.case.bus[:, 2]

    def draw(n):
        Z, J = [], []
        for t in range(n):
            level = 1.0 + 0.1 * np.sin(2 * np.pi * t / 48)
            theta = np.deg2rad(run_dc_pf(net, pd=pd0 * level / 100, pg=None).va_deg)
            z = meter.measure(theta, rng)
            Z.append(z)
            J.append(est.estimate(z).J)
        return np.array(Z), np.array(J)
    return net, meter, est, draw, rng


def test_calibrated_detector_keeps_false_alarms_low_and_catches_attacks(stream):
    net, meter, est, draw, rng = stream
    Z, J = draw(240)
    det = MultiStatDetector(meter.m, DetectorConfig(tests=("magnitude", "mahalanobis",
                                                           "autoencoder", "cusum", "chi2"),
                                                    tau_vote=2, ae_epochs=60))
    thr = det.calibrate(Z, J=J)
    assert set(thr) >= {"magnitude", "mahalanobis", "autoencoder", "cusum", "chi2"}
    Zt, Jt = draw(300)
    clean = [det.step(z, J=j) for z, j in zip(Zt, Jt)]
    fpr = np.mean([o.flag for o in clean])
    assert fpr < 0.05
    assert np.median([o.score for o in clean]) < 0.1
    assert all(0.0 <= o.score <= 1.0 for o in clean)
    det.reset()
    sparse = SparseAttack(rho=0.2, magnitude=(0.5, 1.0))
    attacked = []
    for z in Zt[:100]:
        za = z + sparse.vector(z, meter.sigma, rng)
        attacked.append(det.step(za, J=est.estimate(za).J))
    assert np.mean([o.flag for o in attacked]) > 0.9
    assert np.median([o.score for o in attacked]) > 0.9
    assert all(set(o.votes) == set(det.config.tests) for o in attacked)


def test_stealthy_attack_on_the_right_H_escapes_the_chi2_vote(stream):
    net, meter, est, draw, rng = stream
    Z, J = draw(100)
    det = MultiStatDetector(meter.m, DetectorConfig(tests=("chi2",), tau_vote=1))
    det.calibrate(Z, J=J)
    att = StealthyAttack(Knowledge("exact"), scale=0.05)
    z = Z[0] + att.dc_vector(est.H, meter.model.nonref, net.n_bus, rng)
    assert not det.step(z, J=est.estimate(z).J).votes["chi2"]


def test_state_round_trips_and_gives_identical_verdicts(stream, tmp_path):
    net, meter, est, draw, rng = stream
    Z, J = draw(120)
    det = MultiStatDetector(meter.m, DetectorConfig(ae_epochs=20))
    det.calibrate(Z)
    path = tmp_path / "det.json"
    det.save(path)
    back = MultiStatDetector.load(path)
    Zt, _ = draw(30)
    for z in Zt:
        a, b = det.step(z), back.step(z)
        assert a.flag == b.flag and a.votes == b.votes
        assert a.stats == pytest.approx(b.stats) and a.score == pytest.approx(b.score)


def test_detector_input_checks(stream):
    net, meter, est, draw, rng = stream
    det = MultiStatDetector(meter.m)
    with pytest.raises(CalibrationError, match="not calibrated"):
        det.step(np.zeros(meter.m))
    with pytest.raises(CalibrationError, match="too short"):
        det.calibrate(np.zeros((5, meter.m)))
    with pytest.raises(CalibrationError, match="chi2"):
        MultiStatDetector(meter.m, DetectorConfig(tests=("chi2", "cusum"))).calibrate(
            np.ones((40, meter.m)))
    Z, _ = draw(60)
    det = MultiStatDetector(meter.m, DetectorConfig(tests=("magnitude", "cusum"), tau_vote=1))
    det.calibrate(Z)
    with pytest.raises(MeasurementError):
        det.step(np.zeros(meter.m + 1))
    z = Z[0].copy()
    z[3] = np.nan
    with pytest.raises(MeasurementError):
        det.step(z)
    with pytest.raises(ValueError, match="unknown tests"):
        DetectorConfig(tests=("oracle",))
    with pytest.raises(ValueError, match="tau_vote"):
        DetectorConfig(tests=("magnitude",), tau_vote=2)


@pytest.mark.parametrize("seed", range(5))
def test_cusum_catches_a_persistent_shift_and_restarts_after_it(seed):
    rng = np.random.default_rng(seed)
    m = 50
    det = MultiStatDetector(m, DetectorConfig(tests=("mahalanobis", "cusum"), tau_vote=1))
    det.calibrate(1 + 0.01 * rng.normal(size=(400, m)))
    clean = [det.step(1 + 0.01 * rng.normal(size=m)).votes["cusum"] for _ in range(200)]
    assert np.mean(clean) <= 0.05
    # a shift of one standard deviation of the Mahalanobis statistic, held
    drift = np.sqrt(det.maha_std) * det.scale
    during = [det.step(1 + 0.01 * rng.normal(size=m) + drift).votes["cusum"]
              for _ in range(100)]
    assert during.index(True) <= 25 and sum(during) >= 5
    after = [det.step(1 + 0.01 * rng.normal(size=m)).votes["cusum"] for _ in range(60)]
    assert sum(after[10:]) <= 2                 # no memory of the shift once it is over


def test_metrics_on_a_hand_checked_stream():
    attack = [0, 1, 1, 1, 0, 0, 1, 1, 0, 0]
    flags = [1, 0, 1, 0, 0, 0, 0, 0, 0, 1]
    burst = [-1, 0, 0, 0, -1, -1, 1, 1, -1, -1]
    kinds = [None, "stealthy", "stealthy", "stealthy", None, None, "sparse", "sparse", None, None]
    m = detection_metrics(attack, flags, burst, kinds)
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (1, 2, 4, 3)
    assert m["recall"] == pytest.approx(1 / 5) and m["precision"] == pytest.approx(1 / 3)
    assert m["fpr"] == pytest.approx(2 / 5)
    f1 = 2 * (1 / 3) * (1 / 5) / (1 / 3 + 1 / 5)
    assert m["f1"] == pytest.approx(f1) and m["eta_q"] == pytest.approx(f1 * 0.6)
    assert m["burst_recall"] == pytest.approx(0.5) and m["bursts"] == 2
    assert m["by_kind"]["stealthy"]["recall"] == pytest.approx(1 / 3)
    assert m["by_kind"]["stealthy"]["burst_recall"] == 1.0
    assert m["by_kind"]["sparse"]["recall"] == 0.0 and m["by_kind"]["sparse"]["fp"] == 2
    with pytest.raises(ValueError):
        detection_metrics([1, 0], [1])


def test_every_test_fires_at_about_its_nominal_rate_on_fresh_clean_data():
    """Thresholds are set out of sample: an autoencoder thresholded on its own training error
    would fire on a quarter of fresh clean steps."""
    rng = np.random.default_rng(0)
    m = 71
    A = rng.normal(size=(m, 10))

    def draw(n):
        return 1 + (rng.normal(size=(n, 10)) @ A.T) * 0.01 + 0.005 * rng.normal(size=(n, m))
    det = MultiStatDetector(m, DetectorConfig())
    det.calibrate(draw(200))
    out = [det.step(z) for z in draw(2000)]
    for t in det.config.tests:
        assert np.mean([o.votes[t] for o in out]) < 0.03, t
    assert np.mean([o.flag for o in out]) < 0.03


def test_autoencoder_fires_at_its_nominal_rate_on_fresh_clean_data():
    """Split-conformal threshold: trained on half the buffer, thresholded on the held-out
    half's errors. For exchangeable scores the fresh-step rate given the calibration is
    Beta(n + 1 - k, k) (k the conformal rank of n held-out scores), so the fires among T fresh
    steps are beta-binomial: the count must lie within its 0.1 % and 99.9 % quantiles (with
    the deployed model trained on the whole buffer and the threshold from half-buffer fold
    models, 0.20 % of fresh steps fired against the nominal 1 %)."""
    from scipy.stats import betabinom

    from detection.detector import conformal_quantile
    rng = np.random.default_rng(11)
    m, n_cal, n_fresh = 71, 2000, 5000
    A = rng.normal(size=(m, 10))

    def draw(n):
        return 1 + (rng.normal(size=(n, 10)) @ A.T) * 0.01 + 0.005 * rng.normal(size=(n, m))
    det = MultiStatDetector(m, DetectorConfig(ae_epochs=60))
    det.calibrate(draw(n_cal))
    fires = sum(det.step(z).votes["autoencoder"] for z in draw(n_fresh))
    n_hold = n_cal // 2
    k = int(np.ceil((n_hold + 1) * 0.99))
    law = betabinom(n_fresh, n_hold + 1 - k, k)
    assert law.ppf(0.001) <= fires <= law.ppf(0.999), fires / n_fresh
    # the conformal rank: the ceil((n + 1) level)-th smallest; the largest when n is too small
    scores = np.arange(1.0, 101.0)
    assert conformal_quantile(scores, 0.99) == 100.0 and conformal_quantile(scores, 0.9) == 91.0
    assert conformal_quantile(scores[:10], 0.99) == 10.0
    # a saved detector scores as the original (its autoencoder standardisation included)
    restored = MultiStatDetector.from_state_dict(det.state_dict())
    z = draw(1)[0]
    assert restored.step(z).stats["autoencoder"] == pytest.approx(
        det.statistics(z)["autoencoder"])


def test_a_solo_test_raises_the_flag_alone_and_the_score_counts_it():
    rng = np.random.default_rng(3)
    m = 40
    det = MultiStatDetector(m, DetectorConfig(tests=("magnitude", "mahalanobis", "chi2"),
                                              tau_vote=2, solo=("chi2",)))
    Z = 1 + 0.01 * rng.normal(size=(300, m))
    J = rng.chisquare(20, 300)
    det.calibrate(Z, J=J)
    z = 1 + 0.01 * rng.normal(size=m)
    quiet = det.step(z, J=5.0)
    assert not quiet.flag and quiet.score < 0.05
    alarm = det.step(z, J=10 * det.thresholds["chi2"])           # the residual test alone
    assert alarm.votes["chi2"] and alarm.n_votes == 1 and alarm.flag and alarm.score > 0.99
    # two votes of the other tests flag as before
    far = z + 50 * det.scale
    one = det.step(far, J=5.0)
    assert one.votes["magnitude"] + one.votes["mahalanobis"] == 2 and one.flag
    det2 = MultiStatDetector(m, DetectorConfig(tests=("magnitude", "mahalanobis", "chi2"),
                                               tau_vote=2, solo=()))
    det2.calibrate(Z, J=J)
    assert not det2.step(z, J=10 * det.thresholds["chi2"]).flag   # a vote of 1 of 3
    with pytest.raises(ValueError, match="solo"):
        DetectorConfig(tests=("magnitude",), solo=("chi2",))
    restored = MultiStatDetector.from_state_dict(det.state_dict())
    assert restored.config.solo == ("chi2",)
    assert restored.step(z, J=10 * det.thresholds["chi2"]).flag


def test_a_restored_detector_takes_a_new_decision_rule_and_refuses_other_settings():
    """A sensitivity level that changes the vote threshold reuses the frozen thresholds with
    the new rule; a setting that needs recalibration (the percentile) is refused, never
    silently ignored."""
    from dataclasses import replace

    rng = np.random.default_rng(5)
    Z = 1 + 0.01 * rng.normal(size=(300, 40))
    J = rng.chisquare(20, 300)
    cfg = DetectorConfig(tests=("magnitude", "mahalanobis", "chi2"), tau_vote=2)
    det = MultiStatDetector(Z.shape[1], cfg)
    det.calibrate(Z, J=J)
    state = det.state_dict()
    one = MultiStatDetector.from_state_dict(state, replace(cfg, tau_vote=1))
    assert one.config.tau_vote == 1 and one.thresholds == det.thresholds
    z, big_j = Z[0], 10 * det.thresholds["chi2"]           # the residual test's vote only
    votes = det.step(z, J=big_j)
    assert votes.n_votes == 1 and not votes.flag
    assert one.step(z, J=big_j).flag
    solo = MultiStatDetector.from_state_dict(state, replace(cfg, solo=("chi2",)))
    assert solo.config.solo == ("chi2",)
    with pytest.raises(CalibrationError, match="percentile"):
        MultiStatDetector.from_state_dict(state, replace(cfg, percentile=95.0))


@pytest.mark.parametrize("solo,tau", [(("chi2",), 2), ((), 1), ((), 3),
                                      (("magnitude", "mahalanobis", "chi2"), 1)])
def test_the_vectorised_score_equals_the_test_by_test_reference(solo, tau):
    """score(): one vectorised call on cached constants, the same eta as the test-by-test
    computation (to 1e-15), across decision rules and after a recalibration."""
    rng = np.random.default_rng(11)
    m = 30
    det = MultiStatDetector(m, DetectorConfig(tests=("magnitude", "mahalanobis", "chi2"),
                                              tau_vote=tau, solo=solo))
    for round_ in range(2):
        Z = 1 + 0.01 * rng.normal(size=(200, m))
        det.calibrate(Z, J=rng.chisquare(20 + round_, 200))
        for _ in range(50):
            z = 1 + 0.01 * (1 + 3 * rng.random()) * rng.normal(size=m)
            stats = det.statistics(z, J=float(rng.chisquare(20) * (1 + 3 * rng.random())))
            assert det.score(stats) == pytest.approx(det._score_reference(stats), abs=1e-15)
        stats = dict.fromkeys(stats, 0.0)                   # the 1e-300 floor
        assert det.score(stats) == pytest.approx(det._score_reference(stats), abs=1e-15)


def test_an_exact_chi2_law_sets_the_residual_threshold_not_the_buffer():
    """chi2_dof: the residual test's threshold and median are the law's (a fresh clean step
    then exceeds it with probability exactly 1 - percentile), whatever the buffer drew;
    without it they are the buffer's percentile and median."""
    from scipy.stats import chi2

    rng = np.random.default_rng(5)
    m, dof = 30, 20
    Z = 1 + 0.01 * rng.normal(size=(200, m))
    J = rng.chisquare(dof, 200)
    cfg = DetectorConfig(tests=("magnitude", "mahalanobis", "chi2"), tau_vote=2,
                         solo=("chi2",))
    empirical = MultiStatDetector(m, cfg)
    empirical.calibrate(Z, J=J)
    assert empirical.thresholds["chi2"] == pytest.approx(np.percentile(J, 99.0))
    exact = MultiStatDetector(m, cfg)
    exact.calibrate(Z, J=J, chi2_dof=dof)
    assert exact.thresholds["chi2"] == pytest.approx(chi2.ppf(0.99, dof), rel=1e-12)
    assert exact.medians["chi2"] == pytest.approx(chi2.median(dof), rel=1e-12)
    assert exact.thresholds["magnitude"] == empirical.thresholds["magnitude"]
    fresh = rng.chisquare(dof, 200_000)
    assert np.mean(fresh > exact.thresholds["chi2"]) == pytest.approx(0.01, abs=1.5e-3)
    for bad in (0, -3, 2.5):
        with pytest.raises(CalibrationError, match="chi2_dof"):
            MultiStatDetector(m, cfg).calibrate(Z, J=J, chi2_dof=bad)


def test_a_zero_threshold_gives_a_soft_vote_that_matches_the_hard_one():
    """A CUSUM that stayed at 0 on >= 99 % of the clean buffer has threshold 0 (any positive
    sum votes): the soft score must follow that vote, not turn into NaN or a constant 1."""
    rng = np.random.default_rng(3)
    m = 20
    det = MultiStatDetector(m, DetectorConfig(tests=("magnitude", "cusum"), tau_vote=1))
    det.calibrate(1 + 0.01 * rng.normal(size=(200, m)))
    det.thresholds["cusum"] = 0.0
    det.medians["cusum"] = 0.0
    quiet = {"magnitude": 0.0, "cusum": 0.0}
    loud = {"magnitude": 0.0, "cusum": 0.3}
    assert det.score(quiet) == pytest.approx(0.0, abs=1e-6)
    assert det.score(loud) == pytest.approx(1.0, abs=1e-6)
    for stats in (quiet, loud):
        assert det.score(stats) == pytest.approx(det._score_reference(stats), abs=1e-15)
