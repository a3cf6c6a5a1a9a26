"""State estimation and bad-data tests: chi-squared laws on clean data, reuse of the
factorisation, the LNR test, the Kalman innovation test, typed errors, and pandapower's
chi-squared analysis on the same clean data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from detection import (
    ACStateEstimator,
    DCStateEstimator,
    KalmanTracker,
    MeasurementError,
    Meter,
    UnobservableError,
    chi2_test,
    largest_normalized_residual,
    lnr_threshold,
)
from gridopt import MeasurementSet, Network, load_case, run_ac_pf, run_dc_pf


def _dc_setup(name="case118", x=None):
    net = Network(load_case(name))
    meter = Meter(net, model="dc", sigma=0.01)
    theta = np.deg2rad(run_dc_pf(net, x=x).va_deg)
    return net, meter, theta


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_dc_wls_residual_follows_chi2_and_false_alarm_rate_is_alpha(name, rng):
    net, meter, theta = _dc_setup(name)
    est = DCStateEstimator(meter)
    J = np.array([est.estimate(meter.measure(theta, rng)).J for _ in range(3000)])
    assert est.dof == meter.m - meter.n
    assert stats.kstest(J, "chi2", args=(est.dof,)).pvalue > 0.01
    thr = stats.chi2.ppf(0.99, est.dof)
    far = np.mean(thr < J)
    assert abs(far - 0.01) < 4 * np.sqrt(0.01 * 0.99 / J.size)


def test_ac_wls_residual_follows_chi2(rng):
    net = Network(load_case("case30"))
    pf = run_ac_pf(net, tol=1e-12)
    meter = Meter(net, model="ac")
    est = ACStateEstimator(meter)
    out = [est.estimate(meter.measure(pf.v, rng)) for _ in range(1000)]
    assert all(e.converged for e in out)
    J = np.array([e.J for e in out])
    assert stats.kstest(J, "chi2", args=(est.dof,)).pvalue > 0.01
    # the estimate is the true state to within the noise
    err = np.abs(np.abs(out[0].voltage) - pf.vm)
    assert err.max() < 0.01


def test_dc_factorisation_is_reused_until_the_reactances_change(rng):
    net, meter, theta = _dc_setup()
    est = DCStateEstimator(meter)
    z = meter.measure(theta, rng)
    first = est.estimate(z)
    est.set_reactance(None)
    assert est.factorizations == 1
    for _ in range(3):                      # the estimator matrix kicks in from the 2nd use
        again = est.estimate(z)
        assert np.allclose(again.state, first.state) and pytest.approx(first.J) == again.J
    assert est.K is not None and est.factorizations == 1
    x = net.reactances({6: 0.2, 40: -0.15})
    est.set_reactance(x)
    assert est.factorizations == 2 and est.K is None
    fresh = DCStateEstimator(Meter(net, model="dc", sigma=0.01), x)
    z = meter.measure(np.deg2rad(run_dc_pf(net, x=x).va_deg), rng)
    a, b = est.estimate(z), fresh.estimate(z)
    assert np.allclose(a.state, b.state) and pytest.approx(b.J) == a.J


def test_largest_normalized_residual_names_the_bad_channel(rng):
    net, meter, theta = _dc_setup("case30")
    est = DCStateEstimator(meter)
    z = meter.measure(theta, rng)
    z[17] += 0.3                                    # a gross error on one flow channel
    e = est.estimate(z)
    flag, _ = chi2_test(e, 0.01)
    lnr = largest_normalized_residual(est, e)
    assert flag and lnr["flag"] and lnr["index"] == 17
    assert lnr["channel"] == meter.labels[17]
    net2 = Network(load_case("case118"))
    ac_meter = Meter(net2, model="ac")
    ac = ACStateEstimator(ac_meter)
    v = run_ac_pf(net2).v
    z = ac_meter.measure(v, rng)
    z[250] += 0.2
    res = largest_normalized_residual(ac, ac.estimate(z))
    assert res["index"] == 250 and res["flag"]


def test_lnr_false_alarm_rate_on_clean_data_is_at_most_alpha(rng):
    """The maximum of m normalised residuals against the per-channel 3.0 flags most clean
    scans; against the Bonferroni threshold at most alpha of them (binomial tolerance)."""
    from scipy.stats import binom, norm
    net, meter, theta = _dc_setup("case118")
    est = DCStateEstimator(meter)
    n, alpha = 4000, 0.05
    flags, classic = 0, 0
    for _ in range(n):
        e = est.estimate(meter.measure(theta, rng))
        res = largest_normalized_residual(est, e, alpha=alpha)
        flags += res["flag"]
        classic += res["value"] > 3.0
    m = res["tested_channels"]
    assert res["threshold"] == pytest.approx(norm.isf(alpha / (2 * m))) and res["alpha"] == alpha
    assert lnr_threshold(m, alpha) == res["threshold"]
    # the union bound holds with equality only for uncorrelated residuals: at most alpha,
    # and not far below it (these residuals are weakly correlated)
    assert flags <= binom.ppf(0.999, n, alpha)
    assert flags >= binom.ppf(0.001, n, alpha / 2)
    assert classic / n > 0.5
    # an explicit threshold is used as given
    fixed = largest_normalized_residual(est, e, threshold=3.0)
    assert fixed["threshold"] == 3.0 and fixed["alpha"] is None
    with pytest.raises(ValueError, match="alpha"):
        lnr_threshold(m, 0.0)


def test_the_readme_detection_example_does_not_flag_its_clean_data():
    """README's AC case118 example: LNR 4.10 on q_from[branch 57] is below the Bonferroni
    threshold for 726 channels (4.35 at alpha = 0.01); the per-channel 3.0 flagged it."""
    net = Network(load_case("case118"))
    meter = Meter(net, model="ac")
    est = ACStateEstimator(meter)
    z = meter.measure(run_ac_pf(net).v, np.random.default_rng(0))
    e = est.estimate(z)
    assert not chi2_test(e, alpha=0.01)[0]
    res = largest_normalized_residual(est, e)
    assert res["channel"] == "q_from[branch 57]" and res["value"] == pytest.approx(4.098, abs=1e-3)
    assert not res["flag"] and res["threshold"] == pytest.approx(4.347, abs=1e-3)


def test_kalman_innovation_follows_chi2_and_flags_an_attack(rng):
    net, meter, theta = _dc_setup("case30")
    est = DCStateEstimator(meter)
    q = 1e-6
    kf = KalmanTracker(meter, q=q, p0=1e-4)
    kf.reset(est.estimate(meter.measure(theta, rng)).state)
    nis = []
    theta_t = theta.copy()
    nonref = meter.model.nonref
    for _ in range(600):     # the truth is the filter's own model: a random walk of variance q
        theta_t[nonref] += rng.normal(scale=np.sqrt(q), size=nonref.size)
        step = kf.step(meter.measure(theta_t, rng), H=est.H, z0=est.z0)
        nis.append(step.nis)
    nis = np.array(nis[50:])                        # after the filter has settled
    assert stats.kstest(nis, "chi2", args=(meter.m,)).pvalue > 0.001
    z = meter.measure(theta_t, rng)
    z[:10] += 0.1
    assert kf.step(z, H=est.H, z0=est.z0).flag


def test_bad_measurement_vectors_are_typed_errors(rng):
    net, meter, theta = _dc_setup("case30")
    est = DCStateEstimator(meter)
    with pytest.raises(MeasurementError, match="71 channels"):
        est.estimate(np.zeros(70))
    z = meter.measure(theta, rng)
    z[[3, 40]] = np.nan
    with pytest.raises(MeasurementError, match="p_inj\\[bus 4\\]"):
        est.estimate(z)
    ac = ACStateEstimator(Meter(net, model="ac"))
    with pytest.raises(MeasurementError):
        ac.estimate(np.full(5, 1.0))


def test_unobservable_measurement_set_names_the_buses():
    net = Network(load_case("case30"))
    # bus 26 hangs on branch 34 (25-26) only: without that flow and the injections at buses
    # 25 and 26, nothing measures its angle
    inj = np.setdiff1d(np.arange(net.n_bus), [24, 25])
    flows = np.setdiff1d(np.arange(net.n_branch), [33])
    meter = Meter(net, MeasurementSet(p_inj=inj, p_from=flows), model="dc", sigma=0.01)
    with pytest.raises(UnobservableError, match="unobservable") as err:
        DCStateEstimator(meter)
    assert err.value.buses == [26]


def test_pandapower_flags_clean_case14_data_ours_does_not(rng):
    """Clean case14 measurements built from pandapower's power-flow results, noise drawn once
    for both: pandapower's chi-squared analysis flags bad data (its bus Q result includes the
    shunt at bus 9 while its estimator keeps the shunt in Ybus; noise-free J = 112 against the
    threshold 61.7), ours follows the chi-squared law."""
    import pandapower as pp
    import pandapower.estimation as ppest
    import pandapower.networks as pn
    from conftest import matpower_case

    net_pp = pn.case14()
    pp.runpp(net_pp)
    res_bus, res_line = net_pp.res_bus, net_pp.res_line
    v = res_bus.vm_pu.values * np.exp(1j * np.deg2rad(res_bus.va_degree.values))
    net = Network(matpower_case("case14"))
    lines = [(int(f) + 1, int(t) + 1) for f, t in zip(net_pp.line.from_bus, net_pp.line.to_bus)]
    br = net.case.branch
    rows = [int(np.flatnonzero((br[:, 0] == f) & (br[:, 1] == t))[0]) for f, t in lines]
    pos = net.branch_positions(rows)
    b = np.arange(net.n_bus)
    sig = {"p_inj": 0.01, "q_inj": 0.01, "p_from": 0.008, "q_from": 0.008, "vm": 0.004}
    meter = Meter(net, MeasurementSet(p_inj=b, q_inj=b, p_from=pos, q_from=pos, vm=b),
                  model="ac", sigma=sig)
    est = ACStateEstimator(meter)
    assert est.dof == 45                    # pandapower's threshold: chi2.ppf(0.95, 45) = 61.7
    thr = stats.chi2.ppf(0.95, est.dof)
    nb, nl = net.n_bus, len(lines)
    ours, theirs = [], []
    for draw in range(200):
        e = rng.normal(size=meter.m) * meter.sigma
        ours.append(thr < est.estimate(meter.true_values(v) + e).J)
        if draw >= 5:
            continue
        net_pp.measurement.drop(net_pp.measurement.index, inplace=True)
        ep = e * 100.0                       # MW, MVAr (pandapower's bus values: load sign)
        for i in range(nb):
            pp.create_measurement(net_pp, "p", "bus", res_bus.p_mw[i] - ep[i], 1.0, i)
            pp.create_measurement(net_pp, "q", "bus", res_bus.q_mvar[i] - ep[nb + i], 1.0, i)
            pp.create_measurement(net_pp, "v", "bus", res_bus.vm_pu[i] + e[2 * nb + 2 * nl + i],
                                  0.004, i)
        for k in range(nl):
            pp.create_measurement(net_pp, "p", "line", res_line.p_from_mw[k] + ep[2 * nb + k],
                                  0.8, k, side="from")
            pp.create_measurement(net_pp, "q", "line",
                                  res_line.q_from_mvar[k] + ep[2 * nb + nl + k], 0.8, k,
                                  side="from")
        theirs.append(ppest.chi2_analysis(net_pp, init="flat"))
    assert np.mean(ours) < 0.12                 # a 5 % test over 200 draws
    assert all(theirs)


def test_an_unobservable_configuration_leaves_the_estimator_as_it_was(rng):
    net, meter, theta = _dc_setup("case30")
    est = DCStateEstimator(meter)
    z = meter.measure(theta, rng)
    before = est.estimate(z).J
    x = net.x0.copy()
    x[net.branch_positions([33])[0]] = 1e12             # bus 26's only line: no longer seen
    with pytest.raises(UnobservableError):
        est.set_reactance(x)
    assert est.estimate(z).J == pytest.approx(before)
    est.set_reactance(None)                             # and it still answers for x0
    assert est.estimate(z).J == pytest.approx(before)


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_sparse_gain_factorisation_equals_the_dense_cholesky(name, rng, monkeypatch):
    """The fixed-pattern sparse factorisation of G = H'WH gives the dense Cholesky's
    estimates, residuals and residual rises to ~1e-12, configuration after configuration."""
    net, meter, theta = _dc_setup(name)
    sparse = DCStateEstimator(meter)
    dense = DCStateEstimator(Meter(net, model="dc", sigma=0.01))
    dense.sparse_gain = False
    rows = np.arange(0, net.n_branch, max(1, net.n_branch // 8))
    for _ in range(6):
        x = net.x0.copy()
        x[rows] *= 1.0 + rng.uniform(-0.2, 0.2, rows.size)
        sparse.set_reactance(x)
        dense.set_reactance(x)
        assert sparse._sparse and not dense._sparse
        z = meter.measure(np.deg2rad(run_dc_pf(net, x=x).va_deg), rng)
        a, b = sparse.estimate(z), dense.estimate(z)
        np.testing.assert_allclose(a.state, b.state, rtol=1e-11, atol=1e-12)
        assert a.J == pytest.approx(b.J, rel=1e-10)
        c = 0.05 * rng.standard_normal(meter.m)
        assert sparse.residual_rise(c) == pytest.approx(dense.residual_rise(c), rel=1e-10)
    np.testing.assert_allclose(sparse.omega_diag(), dense.omega_diag(), rtol=1e-10)
