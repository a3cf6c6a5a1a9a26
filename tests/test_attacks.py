"""FDI attacks and the residual audit: exact theory (invisibility, projection formula,
principal-angle bound, the ncx2 law) against the estimator itself."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from conftest import rel

from detection import (
    ACStateEstimator,
    BurstProcess,
    BurstState,
    ConfigHistory,
    DCStateEstimator,
    Knowledge,
    LoadLevelAttack,
    Meter,
    SparseAttack,
    StealthyAttack,
    principal_angles_deg,
    run_audit,
)
from detection.audit import residual_rise
from gridopt import ACMeasurementModel, Network, load_case, run_ac_pf, run_dc_pf


def _dc(name="case30", dfacts=None):
    net = Network(load_case(name))
    x = net.reactances(dfacts or {})
    meter = Meter(net, model="dc", sigma=0.01, x=x)
    est = DCStateEstimator(meter, x)
    theta = np.deg2rad(run_dc_pf(net, x=x).va_deg)
    return net, meter, est, theta


def test_stealthy_attack_on_the_defenders_own_H_leaves_J_unchanged(rng):
    net, meter, est, theta = _dc("case118")
    att = StealthyAttack(Knowledge.parse("exact"), scale=0.05)
    for _ in range(20):
        z = meter.measure(theta, rng)
        c = att.dc_vector(est.H, meter.model.nonref, net.n_bus, rng)
        assert np.linalg.norm(c / meter.sigma) > 100          # a large attack ...
        assert rel(est.estimate(z + c).J, est.estimate(z).J) < 1e-9   # ... and invisible


def test_residual_rise_equals_the_projection_formula(rng):
    dfacts = {9: 0.2, 14: -0.2, 30: 0.1}
    net, meter, est, theta = _dc("case30", dfacts)
    H_base = meter.model.H(net.x0).toarray()
    att = StealthyAttack(Knowledge.parse("base"))
    w = 1 / meter.sigma
    Q = sla.orth(est.H * w[:, None])
    P = Q @ Q.T
    z_clean = meter.true_values(theta)
    for _ in range(20):
        c = att.dc_vector(H_base, meter.model.nonref, net.n_bus, rng)
        cw = c * w
        expected = float(np.sum(((np.eye(meter.m) - P) @ cw) ** 2))
        assert rel(est.estimate(z_clean + c).J, expected) < 1e-8       # noise-free J
        assert rel(residual_rise(Q, cw), expected) < 1e-10


def test_smallest_principal_angle_bounds_the_worst_case_rise(rng):
    """For c in Col(W^1/2 H_att[:, S]): lambda >= ||W^1/2 c||^2 sin^2(theta_min), with equality
    for the principal vector."""
    dfacts = {r: float(v) for r, v in enumerate(rng.uniform(-0.3, 0.3, 41))}   # every line
    net, meter, est, _ = _dc("case30", dfacts)
    w = 1 / meter.sigma
    Ha = (meter.model.H(net.x0).toarray() * w[:, None])[:, [3, 7, 20]]   # a targeted attack
    Hd = est.H * w[:, None]
    theta_min = np.deg2rad(principal_angles_deg(Ha, Hd)[0])
    assert theta_min > 1e-3
    Q = sla.orth(Hd)
    for _ in range(200):
        cw = Ha @ rng.normal(size=3)
        assert residual_rise(Q, cw) >= (cw @ cw) * np.sin(theta_min) ** 2 * (1 - 1e-9)
    # the worst case: the vector of Col(Ha) closest to Col(Hd)
    Qa = sla.orth(Ha)
    u, s, vt = np.linalg.svd(Qa.T @ Q)
    worst = Qa @ u[:, 0]
    assert rel(residual_rise(Q, worst), np.sin(theta_min) ** 2) < 1e-8


@pytest.mark.parametrize("knowledge, attack", [("base", "stealthy"), ("lag:2", "stealthy"),
                                               ("base", "sparse")])
def test_monte_carlo_detection_rate_agrees_with_ncx2(knowledge, attack):
    out = run_audit(load_case("case30"), dfacts={9: 0.2, 14: -0.2}, attack=attack,
                    knowledge=knowledge, trials=2500, seed=3)
    dp = out["detection_probability"]
    assert abs(dp["theory"] - dp["monte_carlo"]) < 0.02
    assert dp["theory"] > 0.03                    # the perturbation exposes something


def test_exact_knowledge_gives_detection_probability_alpha():
    out = run_audit(load_case("case30"), dfacts={9: 0.2, 14: -0.2}, attack="stealthy",
                    knowledge="exact", trials=4000, seed=1, alpha=0.05)
    dp = out["detection_probability"]
    assert dp["theory"] == pytest.approx(0.05, abs=1e-9)
    assert abs(dp["monte_carlo"] - 0.05) < 4 * np.sqrt(0.05 * 0.95 / 4000)
    assert out["zero_angles"] == out["n"] and out["residual_rise"]["max"] < 1e-12


def test_no_attack_gives_the_false_alarm_rate():
    out = run_audit(load_case("case118"), attack="none", trials=3000, seed=2)
    far = out["false_alarm_rate"]
    assert far["theory"] == pytest.approx(0.01)
    assert abs(far["monte_carlo"] - 0.01) < 4 * np.sqrt(0.01 * 0.99 / 3000)


def test_ac_stealthy_attack_with_exact_knowledge_is_invisible(rng):
    net = Network(load_case("case30"))
    pf = run_ac_pf(net, tol=1e-12)
    meter = Meter(net, model="ac")
    est = ACStateEstimator(meter)
    att = StealthyAttack(Knowledge.parse("exact"), scale=0.02, vm_scale=0.01)
    model = ACMeasurementModel(net, meter.channels)
    z = meter.true_values(pf.v)
    x0 = model.state_from_voltage(pf.v)
    for _ in range(5):
        c = att.ac_vector(model, pf.v, rng)
        assert np.linalg.norm(c / meter.sigma) > 50
        assert est.estimate(z + c, x0=x0).J < 1e-12


def test_ac_audit_theory_tracks_monte_carlo():
    out = run_audit(load_case("case30"), dfacts={9: 0.2, 14: -0.2}, model="ac",
                    attack="stealthy", knowledge="base", trials=400, seed=5, scale=0.03)
    dp = out["detection_probability"]
    assert out["estimator_converged"] == 400
    assert abs(dp["theory"] - dp["monte_carlo"]) < 4 * dp["monte_carlo_stderr"] + 0.02


def test_targeted_attack_touches_only_its_buses(rng):
    net, meter, est, _ = _dc("case30")
    att = StealthyAttack(Knowledge("exact"), targets=(4, 9))
    c = att.dc_vector(est.H, meter.model.nonref, net.n_bus, rng)
    # only channels whose H rows involve buses 5 and 10 (index 4, 9) move
    involved = np.flatnonzero(np.abs(est.H[:, np.isin(meter.model.nonref, [4, 9])]).sum(1))
    assert set(np.flatnonzero(c)) <= set(involved) and np.count_nonzero(c) > 0
    with pytest.raises(ValueError, match="reference bus"):
        StealthyAttack(targets=(0,)).dc_vector(est.H, meter.model.nonref, net.n_bus, rng)


def test_sparse_attack_fraction_and_proportional_magnitudes(rng):
    z = rng.uniform(0.5, 2.0, 200)
    c = SparseAttack(rho=0.1, magnitude=(0.1, 0.3)).vector(z, np.full(200, 0.01), rng)
    hit = np.flatnonzero(c)
    assert hit.size == 20
    ratio = np.abs(c[hit]) / z[hit]
    assert np.all((ratio >= 0.1) & (ratio <= 0.3))


def test_burst_process_durations_rate_and_determinism():
    def run(seed):
        proc, rng = BurstProcess(p_atk=0.3, l_min=2, l_max=5), np.random.default_rng(seed)
        return [proc.step(rng) for _ in range(5000)]
    a, b = run(7), run(7)
    assert [s.active for s in a] == [s.active for s in b]
    ids = np.array([s.burst_id for s in a])
    lengths = np.bincount(ids[ids >= 0])
    assert lengths.min() >= 2 and lengths.max() <= 5
    assert set(np.unique(lengths)) == {2, 3, 4, 5}
    # a burst starts with probability p_atk on each idle step
    def free(s):           # no burst carries on after step s
        return not s.active or s.step_in_burst == lengths[s.burst_id] - 1
    chances = [i for i in range(1, len(a)) if free(a[i - 1])]
    starts = sum(1 for i in chances if a[i].active)
    assert abs(starts / len(chances) - 0.3) < 0.03
    assert {s.kind for s in a if s.active} == {"sparse", "stealthy"}


def test_knowledge_and_history():
    assert Knowledge.parse("lag:0") == Knowledge("exact")
    with pytest.raises(ValueError):
        Knowledge.parse("lag:x")
    with pytest.raises(ValueError):
        Knowledge.parse("oracle")
    h = ConfigHistory(np.array([1.0, 1.0]))
    for k in range(3):
        h.push(np.array([2.0 + k, 1.0]))
    assert Knowledge.parse("lag:1").reactances(h)[0] == 3.0
    assert Knowledge.parse("exact").reactances(h)[0] == 4.0
    assert Knowledge.parse("base").reactances(h)[0] == 1.0
    assert Knowledge.parse("lag:10").reactances(h)[0] == 1.0


def test_load_level_attack_ramps_up_and_down_and_stays_in_the_day_range(rng):
    att = LoadLevelAttack(tau=0.15, ramp=3)
    for length in (3, 5, 8):
        g = [att.gamma(BurstState(True, "stealthy", 0, j, length)) for j in range(length)]
        expected = [0.15 * min(1, (j + 1) / 3, (length - j) / 3) for j in range(length)]
        assert g == pytest.approx(expected)
        assert max(abs(np.diff([0.0] + g + [0.0]))) <= 0.05 + 1e-12     # never a jump
    assert att.gamma(BurstState(False, None, -1, 0)) == 0.0
    # towards the day's mean, clipped inside the day's range (shrunk by 10 % at each end)
    assert att.draw_sign(1.2, 1.0, rng) == -1.0 and att.draw_sign(0.8, 1.0, rng) == 1.0
    assert att.within(-0.15, 0.7, 0.6, 1.3) == pytest.approx((0.6 + 0.07) / 0.7 - 1)
    assert att.within(0.15, 0.7, 0.6, 1.3) == 0.15
    assert att.within(0.15, 1.3, 0.6, 1.3) == 0.0
    with pytest.raises(ValueError):
        LoadLevelAttack(tau=1.5)
    dp = LoadLevelAttack.injection_change(np.array([0.0, 0.2, 0.3]), 0.1, 0, 0.05)
    assert dp == pytest.approx([-0.05, -0.02, -0.03])


def test_audit_load_attack_theory_matches_monte_carlo():
    case = load_case("case30")
    base = run_audit(case, attack="load", tau=0.05, accuracy=0.01, trials=300, seed=1)
    assert base["residual_rise"]["max"] == pytest.approx(0.0, abs=1e-9)   # no MTD: hidden
    assert base["detection_probability"]["monte_carlo"] < 0.04
    out = run_audit(case, dfacts={1: 0.2, 27: -0.2, 10: 0.2}, attack="load", tau=0.05,
                    tie_bus=22, tie_mw=5.0, accuracy=0.01, trials=600, seed=2)
    dp = out["detection_probability"]
    assert 0.2 < dp["theory"] < 0.98
    assert abs(dp["theory"] - dp["monte_carlo"]) < 4 * dp["monte_carlo_stderr"] + 0.01
    with pytest.raises(ValueError, match="DC"):
        run_audit(case, attack="load", model="ac")
