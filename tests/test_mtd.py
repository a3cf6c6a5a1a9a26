"""Moving-target-defence design (gridopt.mtd): meter accuracy, the injection response an
attacker fakes, the first-order exposure of a D-FACTS line against the exact residual rise, and
the placement; the presets built on them (forecast errors, local generation)."""

from __future__ import annotations

import numpy as np
import pytest

from detection import DCStateEstimator, Meter
from gridopt import MeasurementSet, Network, idx, load_case, run_ac_pf
from gridopt.measurement import ACMeasurementModel
from gridopt.microgrid import attack_directions, preset
from gridopt.mtd import InjectionResponse, line_exposure, place_dfacts, reading_sigma


@pytest.fixture(scope="module")
def case30():
    case = load_case("case30")
    net = Network(case)
    chans = MeasurementSet.dc_default(net)
    return case, net, chans, reading_sigma(net, chans, 0.01, 0.002)


def test_reading_sigma_is_a_fraction_of_the_nominal_reading_with_a_floor(case30):
    _, net, chans, sigma = case30
    z = ACMeasurementModel(net, chans).h(run_ac_pf(net).v)
    assert np.allclose(sigma, np.maximum(0.01 * np.abs(z), 0.002))
    assert sigma.min() == 0.002 and sigma.max() == pytest.approx(0.01 * np.abs(z).max())
    with pytest.raises(ValueError, match="floor"):
        reading_sigma(net, chans, 0.01, 0.0)


def test_an_injection_response_is_seen_exactly_and_leaves_the_residual(case30, rng):
    case, net, chans, sigma = case30
    meter = Meter(net, chans, model="dc", sigma=sigma)
    est = DCStateEstimator(meter)
    resp = InjectionResponse(meter.model)
    theta = np.deg2rad(run_ac_pf(net).va_deg)
    z = meter.measure(theta, rng)
    dp = rng.normal(scale=0.05, size=net.n_bus)
    c = resp.vector(dp)
    a, b = est.estimate(z), est.estimate(z + c)
    assert b.J == pytest.approx(a.J, rel=1e-9)                  # invisible to the residual
    seen = (est.Hs @ (b.state - a.state))[:net.n_bus]
    ref = meter.model.ref
    keep = np.arange(net.n_bus) != ref
    assert np.allclose(seen[keep], dp[keep], atol=1e-10)        # the faked injections
    assert seen[ref] == pytest.approx(-dp[keep].sum(), abs=1e-10)   # balanced at the slack
    assert est.residual_rise(c) == pytest.approx(0.0, abs=1e-12)


def test_first_order_exposure_predicts_the_exact_residual_rise(case30, rng):
    case, net, chans, sigma = case30
    dirs = attack_directions(case, 22)
    E = line_exposure(net, chans, sigma, dirs)
    lines = place_dfacts(E, 5)
    meter = Meter(net, chans, model="dc", sigma=sigma)
    resp = InjectionResponse(meter.model)
    est = DCStateEstimator(meter)
    for j, dp in enumerate(dirs):
        c = resp.vector(dp)
        energy = float(np.sum((c / sigma) ** 2))
        lam = []
        for _ in range(64):
            x = net.x0.copy()
            x[lines] *= 1 + 0.2 * rng.choice([-1.0, 1.0], len(lines))
            est.set_reactance(x)
            lam.append(est.residual_rise(c))
        assert np.mean(lam) / energy == pytest.approx(E[lines, j].sum(), rel=0.15)


def test_the_placement_beats_random_sets_of_the_same_size(case30, rng):
    case, net, chans, sigma = case30
    E = line_exposure(net, chans, sigma, attack_directions(case, 22))
    best = E[place_dfacts(E, 5)].sum(axis=0).min()
    rand = [E[rng.choice(net.n_branch, 5, replace=False)].sum(axis=0).min()
            for _ in range(200)]
    assert best > max(rand)
    assert place_dfacts(E, 0) == [] and len(set(place_dfacts(E, 12))) == 12


def test_preset_loads_forecast_and_local_generation():
    p = preset("ieee30", seed=3)
    base = load_case("case30")
    for m in p.microgrids:
        pd = m.case.bus[:, idx.PD]
        assert pd.sum() == pytest.approx(base.bus[:, idx.PD].sum())   # same total, new mix
        err = m.load_scale / m.forecast_scale - 1.0                    # forecast error
        loaded = pd > 0
        assert 0.02 < err[:, loaded].std() < 0.08
        lag1 = np.mean([np.corrcoef(e[:-1], e[1:])[0, 1] for e in err[:, loaded].T])
        assert lag1 > 0.6                                              # it persists
        net = Network(m.case)
        local = np.setdiff1d(net.gen_rows, net.gen_rows[np.isin(net.gen_bus,
                                                                 net.bus_types.ref)])
        assert m.case.gen[local, idx.PMAX].sum() == pytest.approx(0.9 * m.peak_load_mw)
        up = net.gen_rows[np.isin(net.gen_bus, net.bus_types.ref)]
        assert m.case.gen[up, idx.PMAX].sum() >= m.peak_load_mw - 1e-9
