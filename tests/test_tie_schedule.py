"""Scheduled ties (``EnvConfig.ties = "scheduled"``): a microgrid settles its own tie requests
against the ones its neighbours published for the step, and draws from its own random streams,
so that an environment stepping it alone (what a federated client runs) and one stepping the
whole cluster give it the same steps bit for bit; the neighbours' actions no longer matter."""

from __future__ import annotations

import numpy as np
import pytest

from fedrl.env import EnvConfig, make_env

K = 8


def _env(calibration30, **kw):
    return make_env("ieee30", seed=0, calibration=calibration30, ties="scheduled", k_steps=K,
                    **kw)


def _actions(env, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{a: rng.uniform(env.action_space(a).low, env.action_space(a).high)
             for a in env.possible_agents} for _ in range(K)]


def _run(env, actions, seed=11):
    obs, _ = env.reset(seed=seed)
    out = {a: [obs[a]] for a in env.possible_agents}
    for act in actions:
        o, r, _, _, info = env.step({a: act[a] for a in env.possible_agents})
        for a in env.possible_agents:
            out[a].append((o[a], r[a], info[a]["export_mw"], info[a]["detector"]["flag"]))
    return out


def _same(x, y) -> bool:
    if isinstance(x, np.ndarray):
        return np.array_equal(x, y)
    if isinstance(x, tuple):
        return all(_same(a, b) for a, b in zip(x, y))
    return x == y


def test_one_microgrid_alone_steps_exactly_as_in_the_whole_cluster(calibration30):
    schedule = np.random.default_rng(5).uniform(-1, 1, (4, 4, K))
    full = _env(calibration30)
    full.set_tie_schedule(schedule)
    actions = _actions(full, 1)
    whole = _run(full, actions)
    for name in full.possible_agents:
        alone = _env(calibration30, agents=(name,))
        assert alone.possible_agents == [name]
        alone.set_tie_schedule(schedule)
        mine = _run(alone, actions)[name]
        assert len(mine) == K + 1
        assert all(_same(a, b) for a, b in zip(mine, whole[name])), name


def test_the_neighbours_actions_do_not_matter_and_the_schedule_does(calibration30):
    schedule = np.random.default_rng(6).uniform(-1, 1, (4, 4, K))
    env = _env(calibration30)
    env.set_tie_schedule(schedule)
    actions = _actions(env, 2)
    base = _run(env, actions)
    others = [dict(a) for a in _actions(env, 3)]
    for step, a in zip(others, actions):
        step["mg_1"] = a["mg_1"]                # mg_1 acts as before, its neighbours not
    again = _run(env, others)
    assert all(_same(x, y) for x, y in zip(again["mg_1"], base["mg_1"]))
    # mg_1 (neighbours mg_2, mg_3): export = sum_j clip((p_1j - s_j1 cap) / 2, +-cap)
    cap = env.cluster.tie_capacity_mw
    m = env.mgs[0]
    tie = m.slices[2]
    first = {a: v.copy() for a, v in actions[0].items()}
    first["mg_1"][m.slices[3]] = 0.0                  # connected: alpha_iso = 0
    env.reset(seed=4)
    _, _, _, _, info = env.step(first)
    want = sum(np.clip((first["mg_1"][tie][n] - schedule[j, 0, 0] * cap) / 2, -cap, cap)
               for n, j in enumerate(m.neighbours))
    assert want != 0.0
    assert info["mg_1"]["export_mw"] == pytest.approx(want, abs=1e-12)
    env.set_tie_schedule(-schedule)
    moved = _run(env, actions)
    assert not all(_same(x, y) for x, y in zip(moved["mg_1"], base["mg_1"]))


def test_bad_tie_options_are_refused_with_a_reason(calibration30):
    with pytest.raises(ValueError, match="ties must be"):
        EnvConfig(ties="pairwise")
    with pytest.raises(ValueError, match="needs ties='scheduled'"):
        EnvConfig(agents=("mg_1",))
    with pytest.raises(ValueError, match="distinct"):
        EnvConfig(ties="scheduled", agents=("mg_1", "mg_1"))
    with pytest.raises(ValueError, match="not microgrids"):
        _env(calibration30, agents=("mg_9",))
    coupled = make_env("ieee30", seed=0, calibration=calibration30, k_steps=K)
    with pytest.raises(ValueError, match="needs ties='scheduled'"):
        coupled.set_tie_schedule(np.zeros((4, 4, K)))
    env = _env(calibration30)
    with pytest.raises(ValueError, match="shape"):
        env.set_tie_schedule(np.zeros((4, 4, K + 1)))
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        env.set_tie_schedule(np.full((4, 4, K), 1.5))
    alone = make_env("ieee30", seed=0, ties="scheduled", k_steps=K, agents=("mg_2",))
    with pytest.raises(ValueError, match="cannot calibrate"):
        alone.reset(seed=0)
