"""The defence changes the outcome: attacks with consequences, stealth that only MTD exposes,
islanding that cuts the tie path, the terminal value of stored energy, and islanding statistics
over a run. Each checked against a hand computation, a counterfactual run or the theory."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import ncx2

from fedrl.env import make_env
from fedrl.env.policies import make_policy, run_episodes

WARMUP = 60


def _zeros(env):
    return {a: np.zeros(env.action_space(a).shape) for a in env.agents}


@pytest.fixture(scope="module")
def attacked30():
    """Every step of every MG under a stealthy burst; meters so accurate that the operator's
    estimate is the attacked picture to 1e-4 MW."""
    env = make_env("ieee30", seed=2, warmup_steps=WARMUP, p_atk=1.0, sigma=1e-6,
                   attack_kinds={"stealthy": 1.0})
    env.reset(seed=2)
    return env


def test_an_undetected_attack_mis_schedules_the_import_as_computed_by_hand(attacked30):
    env = attacked30
    env.reset(seed=5)
    m = env.mgs[0]
    _, _, _, _, info = env.step(_zeros(env))
    i = info["mg_1"]
    assert i["attack"]["active"] and not i["detector"]["flag"]
    gamma, tie = i["attack"]["gamma"], i["attack"]["tie_mw"]
    assert gamma != 0.0 and tie != 0.0
    # step 0: dispatched on the forecast and the falsified tie schedule
    f0 = m.mg.forecast(0)[0]
    assert i["believed_load_mw"] == pytest.approx(f0.sum())
    assert i["believed_export_mw"] == pytest.approx(tie) and i["export_mw"] == 0.0
    true0 = m.mg.loads(0)[0]
    assert i["imbalance_mw"] == pytest.approx(true0.sum() - f0.sum() - tie, abs=1e-6)
    assert i["imbalance_cost"] == pytest.approx(m.operator.price * abs(i["imbalance_mw"]))
    # step 1's belief: the attacked estimate (loads (1 + gamma) higher) rolled forward by the
    # forecast's shape at the estimated buses, the forecast elsewhere
    f1 = m.mg.forecast(1)[0]
    expected = f1.copy()
    b = m.operator.est_bus
    expected[b] = true0[b] * (1 + gamma) * f1[b] / f0[b]
    assert np.allclose(m.belief, expected, atol=1e-3)
    _, _, _, _, info = env.step(_zeros(env))
    i1 = info["mg_1"]
    assert i1["believed_load_mw"] == pytest.approx(expected.sum(), abs=1e-3)
    true1 = m.mg.loads(1)[0]
    assert i1["imbalance_mw"] == pytest.approx(true1.sum() - expected.sum()
                                               - i1["attack"]["tie_mw"], abs=1e-3)
    assert i1["delta_cost"] > 0


def test_a_flagged_step_falls_back_to_the_forecast():
    env = make_env("ieee30", seed=4, warmup_steps=WARMUP, p_atk=1.0,
                   attack_kinds={"sparse": 1.0}, sparse_magnitude=(0.5, 0.6))
    env.reset(seed=4)
    _, _, _, _, info = env.step(_zeros(env))
    for m in env.mgs:
        assert info[m.mg.name]["detector"]["flag"]
        assert np.array_equal(m.belief, m.mg.forecast(1)[0])
    _, _, _, _, info = env.step(_zeros(env))
    assert all(i["belief_source"] == "forecast" for i in info.values())


@pytest.fixture(scope="module")
def stealth_runs(calibration30):
    env = make_env("ieee30", seed=0, p_atk=1.0, attack_kinds={"stealthy": 1.0},
                   calibration=calibration30)
    clean = make_env("ieee30", seed=0, p_atk=0.0, calibration=calibration30)
    zero = run_episodes(env, make_policy("zero"), 2, seed=50)
    cf = run_episodes(clean, None, 2, seed=50, actions=[r["actions"] for r in zero])
    mtd = run_episodes(env, make_policy("max_mtd", 1), 2, seed=60)
    return env, zero, cf, mtd


def test_without_mtd_the_stealthy_attack_passes_every_test_at_its_false_alarm_rate(
        stealth_runs):
    env, zero, cf, _ = stealth_runs
    rows = [r["mg"][a] for r in zero for a in env.possible_agents
            if r["mg"][a]["attack"]["active"]]
    clean = [r["mg"][a] for r in cf for a in env.possible_agents]
    n = len(rows)
    assert n >= 300
    for t in env.config.detector.tests:
        p_att = np.mean([x["detector"]["votes"][t] for x in rows])
        p_clean = max(np.mean([x["detector"]["votes"][t] for x in clean]), 0.01)
        # the autoencoder sees a little of the load shift (4-8 % of the steps, calibrated
        # with full-amplitude MTD steps in the warm-up); no other test does, and its vote
        # alone raises no alarm (the flag's bound below)
        slack = 0.07 if t == "autoencoder" else 0.01
        assert p_att <= p_clean + 3 * np.sqrt(p_clean * (1 - p_clean) / n) + slack, t
    assert np.mean([x["detector"]["flag"] for x in rows]) <= 0.05
    assert max(x["attack"]["residual_rise"] for x in rows) < 1e-6     # in Col(H) exactly
    # and it costs: the same actions without the attack are cheaper
    cost_att = np.mean([x["cost"] for r in zero for x in r["mg"].values()])
    cost_clean = np.mean([x["cost"] for x in clean])
    assert cost_att > 1.05 * cost_clean


def test_maximal_mtd_exposes_it_as_the_noncentral_chi2_law_says(stealth_runs):
    env, _, _, mtd = stealth_runs
    fired, theory = [], []
    for r in mtd:
        for m in env.mgs:
            x = r["mg"][m.mg.name]
            if x["attack"]["active"] and x["attack"]["residual_rise"] > 0:
                dof = m.meter.m - m.meter.n
                theory.append(ncx2.sf(m.detector.thresholds["chi2"], dof,
                                      x["attack"]["residual_rise"]))
                fired.append(x["detector"]["votes"]["chi2"])
    n = len(fired)
    assert n >= 300 and np.mean(fired) > 0.7
    p = np.mean(theory)
    assert abs(np.mean(fired) - p) < 4 * np.sqrt(p * (1 - p) / n) + 0.01
    # the environment reports the same law per step (what evaluation averages as certified_pd)
    reported = [float(env.certified_pd(m.mg.name, r["mg"][m.mg.name]["attack"]["residual_rise"]))
                for r in mtd for m in env.mgs
                if r["mg"][m.mg.name]["attack"]["active"]
                and r["mg"][m.mg.name]["attack"]["residual_rise"] > 0]
    np.testing.assert_allclose(reported, theory, rtol=1e-12)


def test_without_mtd_the_certified_detection_probability_is_the_false_alarm_rate(
        stealth_runs):
    env, zero, _, _ = stealth_runs
    for r in zero:
        for m in env.mgs:
            x = r["mg"][m.mg.name]
            if x["attack"]["active"]:
                alpha = ncx2.sf(m.detector.thresholds["chi2"], m.meter.m - m.meter.n, 1e-300)
                got = float(env.certified_pd(m.mg.name, x["attack"]["residual_rise"]))
                assert got == pytest.approx(alpha, abs=1e-6)
            else:
                assert x["attack"]["residual_rise"] == 0.0


def test_islanding_cuts_the_tie_path_and_the_settlement(attacked30):
    env = attacked30
    env.reset(seed=7)
    acts = _zeros(env)
    acts["mg_1"][-1] = 1.0
    _, _, _, _, info = env.step(acts)
    iso, con = info["mg_1"], info["mg_2"]
    assert iso["islanded"] and iso["attack"]["active"]
    assert iso["attack"]["tie_mw"] == 0.0 and iso["believed_export_mw"] == 0.0
    assert iso["imbalance_mw"] == 0.0 and iso["imbalance_cost"] == 0.0
    assert con["attack"]["tie_mw"] != 0.0 and con["imbalance_cost"] > 0.0


def test_stored_energy_left_at_the_end_has_a_value():
    env = make_env("ieee30", seed=8, warmup_steps=WARMUP, p_atk=0.0)
    env.reset(seed=8)
    m = env.mgs[0]
    _, sb, _, _ = m.slices
    infos = None
    for k in range(env.config.k_steps):
        acts = _zeros(env)
        if k < 4:
            acts["mg_1"][sb] = 3.0                      # discharge at full power, then rest
        _, _, _, _, infos = env.step(acts)
    last = infos["mg_1"]["reward_terms"]["storage"]
    w = env.config.reward
    c_base = env._scales[0][0]
    drained = float(np.sum(np.array(infos["mg_1"]["soc_mwh"]) - m.soc0))
    assert drained < -5.0
    assert last == pytest.approx(w.w_storage * w.w_cost * m.operator.energy_price * drained
                                 / (c_base * env.cluster.dt_h))
    assert abs(infos["mg_2"]["reward_terms"]["storage"]) < 1e-6 * abs(last)


def test_islanding_statistics_cover_every_episode_until_reset():
    env = make_env("ieee30", seed=9, warmup_steps=WARMUP, p_atk=0.0)
    for ep in range(2):
        env.reset(seed=ep)
        for k in range(env.config.k_steps):
            acts = _zeros(env)
            if k == 3:
                acts["mg_2"][-1] = 1.0
            env.step(acts)
    st = env.islanding_statistics()
    assert st["events"] == 2 and st["mean_duration"] == 4
    env.reset(seed=3)
    acts = _zeros(env)
    acts["mg_3"][-1] = 1.0
    env.step(acts)
    assert env.islanding_statistics()["open_events"] == 1
    env.reset_islanding_statistics()
    assert env.islanding_statistics()["events"] == 0
