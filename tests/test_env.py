"""The PettingZoo cluster environment: API and seed tests, spaces, infos, bad input, robustness
under extreme actions, calibration persistence, reward bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from fedrl.env import make_env

WARMUP = 60          # a short warm-up keeps the tests quick; the presets use 200 / 280


@pytest.fixture(scope="module")
def env30(calibration30):
    env = make_env("ieee30", seed=0, calibration=calibration30)
    env.reset(seed=3)
    return env


def test_pettingzoo_parallel_api(calibration30):
    parallel_api_test(make_env("ieee30", seed=0, calibration=calibration30), num_cycles=60)


def test_pettingzoo_seed_test(calibration30):
    parallel_seed_test(lambda: make_env("ieee30", seed=0, calibration=calibration30),
                       num_cycles=20)


def _run(env, seed, steps=48, policy="random"):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    traj = [obs]
    rewards = []
    infos = []
    for _ in range(steps):
        if not env.agents:
            break
        acts = {a: rng.uniform(env.action_space(a).low, env.action_space(a).high)
                if policy == "random" else np.zeros(env.action_space(a).shape)
                for a in env.agents}
        obs, rew, term, trunc, info = env.step(acts)
        traj.append(obs)
        rewards.append(rew)
        infos.append(info)
    return traj, rewards, infos


def test_observations_lie_in_their_spaces_and_share_one_size(env30):
    traj, _, _ = _run(env30, 0)
    sizes = {env30.observation_space(a).shape for a in env30.possible_agents}
    assert len(sizes) == 1                         # the federated encoder's input is shared
    for obs in traj:
        for a, o in obs.items():
            assert env30.observation_space(a).contains(o), a
    actions = {a: env30.action_space(a).shape[0] for a in env30.possible_agents}
    assert actions == {"mg_1": 5 + 3 + 2 + 1, "mg_2": 6 + 3 + 3 + 1, "mg_3": 4 + 3 + 3 + 1,
                       "mg_4": 5 + 3 + 2 + 1}


def test_same_seed_same_trajectory(env30):
    a_traj, a_rew, _ = _run(env30, 11)
    b_traj, b_rew, _ = _run(env30, 11)
    for x, y in zip(a_traj, b_traj):
        for agent in x:
            assert np.array_equal(x[agent], y[agent])
    assert a_rew == b_rew
    c_traj, _, _ = _run(env30, 12)
    assert any(not np.array_equal(c_traj[5][k], a_traj[5][k]) for k in a_traj[5])


def test_infos_carry_ground_truth_and_physics(env30):
    traj, rewards, infos = _run(env30, 5)
    kinds = set()
    w = env30.config.reward
    for step_info, step_rew in zip(infos, rewards):
        for agent, info in step_info.items():
            for key in ("attack", "detector", "cost", "delta_cost", "shed_mw", "violations",
                        "islanded", "ac_fallback", "opf_failed", "clipped", "reward_terms",
                        "imbalance_mw", "believed_load_mw", "belief_source"):
                assert key in info
            assert set(info["detector"]["votes"]) == set(env30.config.detector.tests)
            assert 0.0 <= info["detector"]["score"] <= 1.0
            if info["attack"]["active"]:
                kinds.add(info["attack"]["kind"])
            # the terms recomputed from the infos and the MG's scales, independently of the
            # env's own bookkeeping
            i = env30.possible_agents.index(agent)
            c_base, d_base = env30._scales[i]
            t = info["reward_terms"]
            assert t["cost"] == pytest.approx(-w.w_cost * (info["cost"] - info["reference_cost"])
                                              / c_base)
            assert t["shed"] == pytest.approx(-w.w_shed * info["shed_mw"] / d_base)
            assert t["islanding"] == -w.w_iso * info["islanded"]
            flag, att = info["detector"]["flag"], info["attack"]["active"]
            assert t["detection"] == w.b_det * (flag and att)
            assert t["false_alarm"] == -w.p_fa * (flag and not att)
            assert t["mtd"] == pytest.approx(-w.w_mtd * info["mtd_effort"])
            assert step_rew[agent] == pytest.approx(w.r_base + sum(
                v for k, v in t.items() if k != "base"))
    assert kinds == {"sparse", "stealthy"}          # p_atk = 0.45 over 4 x 48 steps


def test_episode_truncates_after_k_steps(env30):
    env30.reset(seed=0)
    for _ in range(48):
        _, _, term, trunc, _ = env30.step({a: np.zeros(env30.action_space(a).shape)
                                           for a in env30.agents})
    assert all(trunc.values()) and not any(term.values()) and env30.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env30.step({})


def test_bad_actions(env30):
    env30.reset(seed=0)
    acts = {a: np.zeros(env30.action_space(a).shape) for a in env30.agents}
    bad = dict(acts)
    bad["mg_2"] = np.full(env30.action_space("mg_2").shape, np.nan)
    with pytest.raises(ValueError, match="NaN or Inf"):
        env30.step(bad)
    with pytest.raises(ValueError, match="no action for mg_3"):
        env30.step({k: v for k, v in acts.items() if k != "mg_3"})
    with pytest.raises(ValueError, match="entries"):
        env30.step({**acts, "mg_1": np.zeros(3)})
    big = dict(acts)
    big["mg_1"] = np.full(env30.action_space("mg_1").shape, 1e6)
    _, _, _, _, info = env30.step(big)
    assert info["mg_1"]["clipped"] and info["mg_1"]["clip_amount"] > 1e5
    assert not info["mg_2"]["clipped"]


def test_nan_actions_can_be_replaced_and_flagged():
    env = make_env("ieee30", seed=4, warmup_steps=WARMUP, nan_actions="replace")
    env.reset(seed=4)
    acts = {a: np.full(env.action_space(a).shape, np.inf) for a in env.agents}
    _, _, _, _, info = env.step(acts)
    assert all(i["nan_replaced"] for i in info.values())


def test_islanding_follows_the_hysteresis_and_cuts_the_ties(env30):
    env30.reset(seed=0)
    zeros = {a: np.zeros(env30.action_space(a).shape) for a in env30.agents}
    go = dict(zeros)
    go["mg_1"] = zeros["mg_1"].copy()
    go["mg_1"][-1] = 1.0                                 # alpha_iso
    go["mg_1"][-3:-1] = 9.0                              # and ask to export to both neighbours
    _, _, _, _, info = env30.step(go)
    assert info["mg_1"]["islanded"] and info["mg_1"]["export_mw"] == 0.0
    states = [info["mg_1"]["islanded"]]
    for _ in range(5):
        _, _, _, _, info = env30.step(zeros)
        states.append(info["mg_1"]["islanded"])
    assert states == [True, True, True, True, False, False]
    assert info["mg_1"]["reward_terms"]["islanding"] == 0.0


def test_tie_exports_balance_across_the_cluster(env30):
    env30.reset(seed=0)
    acts = {a: np.zeros(env30.action_space(a).shape) for a in env30.agents}
    acts["mg_1"][-3:-1] = [6.0, 4.0]                     # mg_1 offers to mg_2 and mg_3
    acts["mg_2"][-4:-1] = [-6.0, 0.0, 0.0]               # mg_2 asks to import from mg_1
    _, _, _, _, info = env30.step(acts)
    exports = {a: i["export_mw"] for a, i in info.items()}
    assert exports["mg_1"] == pytest.approx(6.0 + 2.0)
    assert exports["mg_2"] == pytest.approx(-6.0)
    assert sum(exports.values()) == pytest.approx(0.0)


def test_calibration_is_saved_and_restored(env30, tmp_path):
    path = tmp_path / "cal.json"
    env30.save_calibration(path)
    other = make_env("ieee30", seed=0, calibration=str(path))
    assert other.calibrated
    a, _, ia = _run(env30, 21, steps=10)
    b, _, ib = _run(other, 21, steps=10)
    # same thresholds, same verdicts (the physics agree to solver precision: the two envs'
    # solvers have different histories)
    for x, y in zip(ia, ib):
        for agent in x:
            dx, dy = x[agent]["detector"], y[agent]["detector"]
            assert dx["votes"] == dy["votes"] and dx["flag"] == dy["flag"]
            assert dx["score"] == pytest.approx(dy["score"], abs=1e-6)
            assert dx["stats"] == pytest.approx(dy["stats"], rel=1e-6)


def test_reference_cost_is_cached_not_resolved(env30, monkeypatch):
    _run(env30, 1)                                   # fills the cache
    calls = {"n": 0}
    for m in env30.mgs:
        orig = m.opf.solve

        def counting(*a, _orig=orig, **k):
            calls["n"] += 1
            return _orig(*a, **k)
        monkeypatch.setattr(m.opf, "solve", counting)
    _run(env30, 2)
    assert calls["n"] == 48 * 4                      # one OPF per MG and step, no reference


def test_unknown_option_is_a_clear_error():
    with pytest.raises(TypeError, match="unknown environment options"):
        make_env("ieee30", warmup=3)
    with pytest.raises(ValueError, match="unknown preset"):
        make_env("ieee57")


@pytest.mark.parametrize("name, steps", [("ieee30", 2000), ("ieee118", 800)])
def test_random_extreme_steps_never_crash(name, steps):
    """Steps over both presets with actions at or far beyond the bounds, NaN and Inf
    (replaced), every islanding pattern: failures are flagged and penalised steps, never
    exceptions, and the features the observation is built from stay finite (the builder's
    counters see what its clipping would hide)."""
    env = make_env(name, seed=9, warmup_steps=WARMUP, nan_actions="replace")
    rng = np.random.default_rng(9)
    env.reset(seed=9)
    w_fail = env.config.reward.w_fail
    failures = clipped = 0
    for _ in range(steps):
        if not env.agents:
            env.reset()
        acts = {}
        for a in env.agents:
            sp = env.action_space(a)
            choice = rng.integers(4)
            if choice == 0:
                act = np.where(rng.random(sp.shape) < 0.5, sp.low, sp.high)
            elif choice == 1:
                act = rng.normal(scale=1e3, size=sp.shape)
            elif choice == 2:
                act = rng.uniform(sp.low, sp.high)
                act[rng.integers(sp.shape[0])] = rng.choice([np.nan, np.inf, -np.inf])
            else:
                act = rng.uniform(sp.low, sp.high)
            acts[a] = act
        obs, rew, _, _, info = env.step(acts)
        for a in obs:
            assert np.isfinite(rew[a]) and env.observation_space(a).contains(obs[a])
            failed = info[a]["opf_failed"] or info[a]["ac_fallback"]
            failures += failed
            assert info[a]["reward_terms"]["failure"] == -w_fail * failed
            clipped += info[a]["clipped"]
    assert all(f.nonfinite == 0 for f in env._features)       # raw features were finite
    assert failures <= 0.01 * steps * len(env.possible_agents)
    assert clipped > 0.15 * steps * len(env.possible_agents)    # the extreme actions did arrive


# ------------------------------------------------------------------ regressions (review)
def test_lagged_attacker_history_restarts_with_each_episode(calibration30):
    env = make_env("ieee30", seed=0, knowledge="lag:2", p_atk=1.0,
                   attack_kinds={"stealthy": 1.0}, calibration=calibration30)
    a = _run(env, 5, steps=6)
    b = _run(env, 5, steps=6)
    for x, y in zip(a[2], b[2]):
        for agent in x:
            assert x[agent]["J"] == y[agent]["J"]


def test_actions_at_the_box_bounds_are_not_reported_as_clipped(env30):
    env30.reset(seed=0)
    acts = {a: env30.action_space(a).high.copy() for a in env30.agents}
    _, _, _, _, info = env30.step(acts)
    assert not any(i["clipped"] for i in info.values())


def test_an_unconverged_ac_check_gives_a_finite_penalised_reward(env30, monkeypatch):
    import fedrl.env.core as envmod
    real = envmod.ac_check

    def broken(opf, res, **kwargs):
        out = real(opf, res, **kwargs)
        out.converged = False
        out.vm[:] = np.nan
        out.losses_mw = float("nan")
        return out
    monkeypatch.setattr(envmod, "ac_check", broken)
    env30.reset(seed=0)
    _, rew, _, _, info = env30.step({a: np.zeros(env30.action_space(a).shape)
                                     for a in env30.agents})
    assert all(np.isfinite(r) for r in rew.values())
    assert all(i["ac_fallback"] and i["reward_terms"]["failure"] < 0 for i in info.values())


def test_a_failed_opf_falls_back_to_the_base_reactances(env30, monkeypatch):
    from gridopt.errors import OPFSolverError
    m = env30.mgs[0]
    real = m.opf.solve
    calls = {"n": 0}

    def first_fails(*a, **k):
        calls["n"] += 1
        if k.get("dx") is not None:
            raise OPFSolverError("forced", status="solver_error")
        return real(*a, **k)
    monkeypatch.setattr(m.opf, "solve", first_fails)
    env30.reset(seed=0)
    acts = {a: np.zeros(env30.action_space(a).shape) for a in env30.agents}
    acts["mg_1"][:5] = 0.2                               # D-FACTS asked, but the OPF fails
    _, _, _, _, info = env30.step(acts)
    assert info["mg_1"]["opf_failed"]
    assert np.array_equal(m.history.current, m.net.x0)
    assert info["mg_1"]["reward_terms"]["mtd"] == 0.0


def test_a_reference_that_cannot_be_solved_gives_no_cost_term(calibration30, monkeypatch):
    from gridopt.errors import OPFSolverError
    env = make_env("ieee30", seed=0, calibration=calibration30)
    m = env.mgs[1]
    real = m.opf.solve
    calls = {"n": 0}

    def no_reference(*a, **k):                  # the first 48 solves are mg_2's references
        calls["n"] += 1
        if calls["n"] <= 48:
            raise OPFSolverError("forced", status="solver_error")
        return real(*a, **k)
    monkeypatch.setattr(m.opf, "solve", no_reference)
    env.reset(seed=0)
    _, rew, _, _, info = env.step({a: np.zeros(env.action_space(a).shape) for a in env.agents})
    i = info["mg_2"]
    assert np.isnan(i["reference_cost"]) and i["delta_cost"] == 0.0
    assert i["reward_terms"]["cost"] == 0.0 and np.isfinite(rew["mg_2"])
    assert np.isfinite(info["mg_1"]["reference_cost"])


def test_an_ac_check_that_raises_is_a_flagged_fallback(env30, monkeypatch):
    import fedrl.env.core as envmod
    real = envmod.ac_check
    calls = {"n": 0}

    def flaky(opf, res, **kwargs):
        calls["n"] += 1
        if opf is env30.mgs[2].opf:
            raise ValueError("no generator left to act as slack")
        return real(opf, res, **kwargs)
    monkeypatch.setattr(envmod, "ac_check", flaky)
    env30.reset(seed=0)
    _, rew, _, _, info = env30.step({a: np.zeros(env30.action_space(a).shape)
                                     for a in env30.agents})
    i = info["mg_3"]
    assert i["ac_fallback"] and i["reward_terms"]["failure"] == -env30.config.reward.w_fail
    assert np.isfinite(rew["mg_3"]) and not info["mg_1"]["ac_fallback"]


@pytest.mark.parametrize("steps", [0, -5, 19])
def test_a_warm_up_shorter_than_a_calibration_buffer_is_refused(steps):
    """``warmup_steps=0`` used to mean the preset's 200 silently."""
    from fedrl.env.config import EnvConfig
    with pytest.raises(ValueError, match="warmup_steps must be an integer >= 20"):
        EnvConfig(warmup_steps=steps)
    assert EnvConfig(warmup_steps=20).warmup_steps == 20


def _rebuilt_physics(monkeypatch) -> None:
    """The reference code paths: every reactance change rebuilds Ybus/Yf/Yt in full
    (Network.admittance) and the DC offset z0 from MATPOWER's B-matrices; the AC check runs
    the general power flow (ac_check(fast=False)); the DC estimator factorises its gain
    matrix by dense Cholesky (DCStateEstimator.sparse_gain = False)."""
    import functools

    import fedrl.env.core as core
    from detection import DCStateEstimator
    from gridopt.measurement import DCMeasurementModel
    from gridopt.network import Admittances
    from gridopt.opf.accheck import ac_check
    monkeypatch.setattr(Admittances, "PARTIAL_FRACTION", -1.0)
    monkeypatch.setattr(DCMeasurementModel, "offset", DCMeasurementModel.offset_rebuilt)
    monkeypatch.setattr(core, "ac_check", functools.partial(ac_check, fast=False))
    monkeypatch.setattr(DCStateEstimator, "sparse_gain", False)


def _mtd_trajectory(env, seed: int, steps: int) -> list:
    from fedrl.env.policies import make_policy
    policy = make_policy("max_mtd", seed=seed)
    obs, _ = env.reset(seed=seed)
    infos: dict = {}
    out = []
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
            infos = {}
        obs, rew, _, _, infos = env.step(policy(env, obs, infos))
        out.append((obs, rew, {a: (i["detector"]["flag"], i["J"], i["cost"],
                                   i["attack"]["residual_rise"], i["vm_min"])
                               for a, i in infos.items()}))
    return out


@pytest.mark.parametrize("preset", ["ieee30", "ieee118"])
def test_refilled_physics_gives_the_rebuilt_trajectory(preset, calibration30, monkeypatch):
    """A fixed-seed trajectory under maximal MTD with attacks on (the default configuration)
    is the same on the fast paths (per-step refills: Ybus entries of the changed branches
    only, z0 by its linear map; the reduced AC check; the sparse gain factorisation) as on
    the reference ones (_rebuilt_physics): flags identical, numbers to 1e-9 (the refills and
    the AC check equal the references to the last bit, z0 to 1e-15, the sparse LDL' the dense
    Cholesky to ~1e-13).
    ieee118's reference angle is 30 degrees, so its z0 is not zero and the map is used."""
    if preset == "ieee30":
        calibration = calibration30
    else:
        env = make_env(preset, seed=0, warmup_steps=20)
        env.reset(seed=0)
        calibration = env.calibration_state()
    fast = _mtd_trajectory(make_env(preset, seed=0, calibration=calibration), 4, 60)
    _rebuilt_physics(monkeypatch)
    ref = _mtd_trajectory(make_env(preset, seed=0, calibration=calibration), 4, 60)
    assert sum(f for step in fast for f, *_ in step[2].values()) > 0     # alarms happened
    for (obs_a, rew_a, inf_a), (obs_b, rew_b, inf_b) in zip(fast, ref):
        for a in obs_a:
            np.testing.assert_allclose(obs_a[a], obs_b[a], rtol=1e-9, atol=1e-9)
            assert rew_a[a] == pytest.approx(rew_b[a], rel=1e-9, abs=1e-9)
            assert inf_a[a][0] == inf_b[a][0]
            np.testing.assert_allclose(inf_a[a][1:], inf_b[a][1:], rtol=1e-9, atol=1e-9)


def test_the_residual_threshold_is_the_chi2_law_of_the_estimator(env30):
    """The hot-start DC model makes clean J exactly chi2(m - n): every MG's residual test
    sits at that law's 99th point, not at a percentile of its 200 warm-up steps."""
    from detection import chi2_threshold
    for m in env30.mgs:
        assert m.detector.thresholds["chi2"] == pytest.approx(
            chi2_threshold(m.estimator.dof, 0.01), rel=1e-12)


def test_warm_up_actions_mix_random_full_amplitude_mtd_and_no_action():
    """The warm-up's three kinds of step, in the configured fractions: a uniform draw over the
    box, every D-FACTS device at +-its maximum (nothing else moving), or no action."""
    from fedrl.env.config import EnvConfig
    env = make_env("ieee30", seed=0, warmup_random_fraction=0.5, warmup_mtd_fraction=0.25)
    m = env.mgs[0]
    sd = m.slices[0]
    rng = np.random.default_rng(0)
    kinds = {"random": 0, "mtd": 0, "zero": 0}
    for _ in range(2000):
        act = env._warmup_action(m, rng)
        if not act.any():
            kinds["zero"] += 1
        elif np.allclose(np.abs(act[sd]), m.dx_max) and not np.delete(act, np.r_[sd]).any():
            kinds["mtd"] += 1
        else:
            assert np.all(act >= m.low) and np.all(act <= m.high)
            kinds["random"] += 1
    cfg = env.config
    assert kinds["random"] / 2000 == pytest.approx(cfg.warmup_random_fraction, abs=0.04)
    assert kinds["mtd"] / 2000 == pytest.approx(cfg.warmup_mtd_fraction, abs=0.04)
    assert kinds["zero"] / 2000 == pytest.approx(0.25, abs=0.04)
    for fr, fm in ((0.8, 0.3), (-0.1, 0.2), (0.5, 1.2)):
        with pytest.raises(ValueError, match="warmup_mtd_fraction"):
            EnvConfig(warmup_random_fraction=fr, warmup_mtd_fraction=fm)
