"""Measurement model: h(x) at a power-flow solution, its Jacobian against finite differences,
and the DC model z = H theta + z0 against the DC power flow."""

from __future__ import annotations

import numpy as np
import pytest

from gridopt import (
    ACMeasurementModel,
    DCMeasurementModel,
    MeasurementSet,
    Network,
    load_case,
    run_ac_pf,
    run_dc_pf,
)


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_h_at_pf_solution_reproduces_flows_and_injections(name):
    case = load_case(name)
    net = Network(case)
    res = run_ac_pf(net, tol=1e-12)
    model = ACMeasurementModel(net, MeasurementSet.full_ac(net))
    z = model.h(res.v) * case.base_mva
    nb, nl = net.n_bus, net.n_branch
    p_inj = np.bincount(net.gen_bus, res.pg[net.gen_rows], nb) - case.bus[:, 2]
    assert np.allclose(z[:nb], p_inj, atol=1e-6)
    assert np.allclose(z[2 * nb:2 * nb + nl], res.pf[net.branch_rows], atol=1e-9)
    assert np.allclose(z[-nb:] / case.base_mva, res.vm)


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_ac_jacobian_matches_finite_differences(name, rng):
    case = load_case(name)
    net = Network(case)
    res = run_ac_pf(net)
    x = net.reactances({5: 0.15, 9: -0.1})
    model = ACMeasurementModel(net, MeasurementSet.full_ac(net), x=x)
    state = model.state_from_voltage(res.v)
    va_ref = float(np.angle(res.v[model.ref]))
    H = model.jacobian(res.v).toarray()
    assert H.shape == (MeasurementSet.full_ac(net).size, model.n_state)
    cols = rng.choice(model.n_state, 25, replace=False)
    h = 1e-7
    for j in cols:
        e = np.zeros(model.n_state)
        e[j] = h
        fd = (model.h(model.voltage_from_state(state + e, va_ref))
              - model.h(model.voltage_from_state(state - e, va_ref))) / (2 * h)
        assert np.max(np.abs(fd - H[:, j])) < 1e-5 * max(1.0, np.max(np.abs(H[:, j])))


def test_dc_model_reproduces_dc_power_flow_and_tracks_dfacts():
    case = load_case("case118")
    net = Network(case)
    chans = MeasurementSet(p_inj=np.arange(net.n_bus), p_from=np.arange(net.n_branch),
                           p_to=np.arange(0, net.n_branch, 3))
    model = DCMeasurementModel(net, chans)
    x = net.reactances({r: 0.2 for r in range(0, 180, 17)})
    dc = run_dc_pf(net, x=x)
    theta = np.deg2rad(dc.va_deg)
    z = model.h(theta, x) * case.base_mva
    assert np.allclose(z[net.n_bus:net.n_bus + net.n_branch],
                       dc.pf[net.branch_rows], atol=1e-8)
    bbus, _, pbusinj, _ = net.dc_matrices(x)
    assert np.allclose(z[:net.n_bus], (bbus @ theta + pbusinj) * case.base_mva, atol=1e-8)
    # H from the fixed pattern equals a dense rebuild from the B-matrices
    H = model.H(x).toarray()
    _, bf, _, _ = net.dc_matrices(x)
    ref = np.vstack([bbus.toarray(), bf.toarray(), -bf.toarray()[::3]])[:, model.nonref]
    assert np.allclose(H, ref)
    assert not np.allclose(H, model.H().toarray())       # D-FACTS moved H


def test_dc_model_rejects_reactive_channels():
    net = Network(load_case("case30"))
    with pytest.raises(ValueError, match="only p_inj"):
        DCMeasurementModel(net, MeasurementSet(vm=[1, 2]))


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_dc_offset_linear_map_equals_the_b_matrices(name):
    """z0 by the precomputed linear map in the branch susceptances equals MATPOWER's
    Bbus theta + Pbusinj / Bf theta + Pfinj built anew, to 1e-12, on random reactance changes,
    reference angles and phase shifters (set on a few branches here)."""
    case = load_case(name)
    case.branch[[2, 7, 11], 9] = [5.0, -3.0, 10.0]         # SHIFT (degrees)
    net = Network(case)
    chans = MeasurementSet(p_inj=np.arange(net.n_bus), p_from=np.arange(net.n_branch),
                           p_to=np.arange(0, net.n_branch, 3))
    model = DCMeasurementModel(net, chans)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = net.x0 * (1 + rng.uniform(-0.3, 0.3, net.n_branch))
        va = float(rng.uniform(-1.0, 1.0))
        want = model.offset_rebuilt(x, va)
        np.testing.assert_allclose(model.offset(x, va), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(model.offset(), model.offset_rebuilt(), rtol=0, atol=1e-12)


def test_ac_model_set_reactance_follows_changes_like_a_new_model():
    """The AC model refills only the changed branches' entries: h and the Jacobian after a
    sequence of set_reactance calls equal those of a model built at the final reactances."""
    net = Network(load_case("case118"))
    chans = MeasurementSet.full_ac(net)
    model = ACMeasurementModel(net, chans)
    rng = np.random.default_rng(5)
    v = run_ac_pf(net).v
    for _ in range(10):
        x = net.x0.copy()
        d = rng.choice(net.n_branch, 8, replace=False)
        x[d] *= rng.uniform(0.7, 1.3, d.size)
        model.set_reactance(x)
        fresh = ACMeasurementModel(net, chans, x)
        np.testing.assert_array_equal(model.h(v), fresh.h(v))
        np.testing.assert_array_equal(model.jacobian(v).data, fresh.jacobian(v).data)
