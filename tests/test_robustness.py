"""Copies and processes the trainer will make: a pickled or deep-copied estimator or
environment behaves exactly as the original; calibration leaves the caller's torch random
stream alone and reports its progress."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from detection import DCStateEstimator, Meter
from detection.detector import train_autoencoder
from fedrl.env import make_env
from gridopt import Network, load_case, run_dc_pf


def test_a_copied_estimator_follows_dfacts_changes_as_the_original(rng):
    net = Network(load_case("case30"))
    meter = Meter(net, model="dc", sigma=0.01)
    est = DCStateEstimator(meter)
    est.estimate(meter.measure(np.deg2rad(run_dc_pf(net).va_deg), rng))
    clones = [pickle.loads(pickle.dumps(est)), copy.deepcopy(est)]
    for dx in ({9: 0.2}, {9: -0.2, 14: 0.2}, {3: 0.1, 20: -0.15}):
        x = net.reactances(dx)
        z = meter.measure(np.deg2rad(run_dc_pf(net, x=x).va_deg), rng)
        est.set_reactance(x)
        want = est.estimate(z).J
        for c in clones:
            c.set_reactance(x)
            assert c.estimate(z).J == pytest.approx(want, rel=1e-12)
            assert np.shares_memory(c.Hs.data, c._HsT.data)


@pytest.fixture(scope="module")
def running_env(calibration30):
    env = make_env("ieee30", seed=0, calibration=calibration30)
    env.reset(seed=11)
    rng = np.random.default_rng(1)
    actions = [{a: rng.uniform(env.action_space(a).low, env.action_space(a).high)
                for a in env.possible_agents} for _ in range(14)]
    for a in actions[:4]:
        env.step(a)
    return env, actions[4:]


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_copied_environment_steps_exactly_as_the_original(running_env, how):
    env, actions = running_env
    twin = pickle.loads(pickle.dumps(env)) if how == "pickle" else copy.deepcopy(env)
    original = copy.deepcopy(env)          # leave the fixture's env for the other case
    for a in actions:
        o1, r1, _, _, i1 = original.step(a)
        o2, r2, _, _, i2 = twin.step(a)
        assert r1 == r2
        assert all(np.array_equal(o1[k], o2[k]) for k in o1)
        assert [i1[k]["J"] for k in i1] == [i2[k]["J"] for k in i2]
        assert [i1[k]["detector"]["flag"] for k in i1] == [i2[k]["detector"]["flag"]
                                                           for k in i2]


def test_calibration_leaves_the_callers_torch_stream():
    import torch
    torch.manual_seed(123)
    want = torch.rand(5)
    torch.manual_seed(123)
    train_autoencoder(np.random.default_rng(0).normal(size=(40, 8)), (6, 3), 2, 1e-3, seed=0)
    assert torch.equal(torch.rand(5), want)


def test_calibration_reports_progress():
    env = make_env("ieee30", seed=1, warmup_steps=25)
    seen = []
    env.calibrate(progress=lambda done, total, what: seen.append((done, total, what)))
    assert [d for d, _, _ in seen] == list(range(1, 30))
    assert {t for _, t, _ in seen} == {29} and seen[-1][2] == "detector mg_4"
    assert env.calibrated
