"""Microgrid presets, tie settlement, the islanding hysteresis and the event tracker."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from gridopt import DCMeasurementModel, MeasurementSet, Network, load_case
from gridopt.cluster import (
    IslandingController,
    IslandingEventTracker,
    Snapshot,
    net_exports,
    settle_ties,
)
from gridopt.microgrid import PAPER_TOPOLOGY, daily_profile, dfacts_ranking, preset


def test_ieee30_preset_is_the_papers_setup():
    p = preset("ieee30")
    assert [len(m.dfacts) for m in p.microgrids] == [5, 6, 4, 5]
    assert sum(len(m.dfacts) for m in p.microgrids) == 20
    for m in p.microgrids:
        assert [(u.bus, u.e_mwh, u.p_mw) for u in m.bes] == [(10, 10, 3), (20, 12, 3),
                                                              (25, 8, 3)]
        assert m.boundary_bus == 22 and m.case.n_branch == 41
    assert p.neighbours(0) == [1, 2] and p.neighbours(1) == [0, 2, 3]
    assert p.neighbours(2) == [0, 1, 3] and p.neighbours(3) == [1, 2]
    assert p.v_band == (0.94, 1.06) and p.warmup_steps == 200
    # each MG's devices sit where they expose its attacks best (greedy): a smaller set is the
    # prefix of a larger one when the load mixes agree, so MG3's 4 lines lie inside MG2's 6
    assert {d.row for d in p.microgrids[2].dfacts} <= {d.row for d in p.microgrids[1].dfacts}


def test_ieee118_preset():
    p = preset("ieee118")
    assert all(10 <= len(m.dfacts) <= 12 for m in p.microgrids)
    assert all(len(m.bes) == 6 for m in p.microgrids)
    assert all(m.boundary_bus == 44 and m.case.n_gen == 54 for m in p.microgrids)
    assert p.ties == PAPER_TOPOLOGY and p.warmup_steps == 280
    assert len({tuple(u.bus for u in m.bes) for m in p.microgrids}) == 4


def test_dfacts_ranking_puts_the_most_moving_lines_first():
    ranking = dfacts_ranking("case30")
    net = Network(load_case("case30"))
    model = DCMeasurementModel(net, MeasurementSet.dc_default(net))
    H0 = model.H().toarray() / 0.01

    def angle(row):
        x = net.x0.copy()
        x[net.branch_positions([row - 1])[0]] *= 1.2
        return np.max(sla.subspace_angles(H0, model.H(x).toarray() / 0.01))
    top, bottom = angle(ranking[0]), angle(ranking[-1])
    assert top > bottom
    assert top >= max(angle(r) for r in ranking[1:6]) - 1e-12


def test_load_profile_and_noise_are_deterministic_per_seed():
    prof = daily_profile()
    assert prof.shape == (48,) and prof.max() == pytest.approx(1.0) and prof.min() > 0.55
    a, b, c = preset("ieee30", seed=1), preset("ieee30", seed=1), preset("ieee30", seed=2)
    assert np.array_equal(a.microgrids[0].load_scale, b.microgrids[0].load_scale)
    assert not np.array_equal(a.microgrids[0].load_scale, c.microgrids[0].load_scale)
    assert not np.array_equal(a.microgrids[0].load_scale, a.microgrids[1].load_scale)


def test_tie_settlement_is_antisymmetric_capped_and_zero_when_islanded():
    ties = PAPER_TOPOLOGY
    req = {(0, 1): 8.0, (1, 0): -4.0, (0, 2): 20.0, (2, 0): 0.0, (1, 2): 3.0, (2, 1): 3.0,
           (1, 3): -1.0, (3, 1): 5.0, (2, 3): 2.0, (3, 2): 0.0}
    out = settle_ties(req, ties, 9.0, [False] * 4)
    assert out[(0, 1)] == 6.0 and out[(1, 0)] == -6.0
    assert out[(0, 2)] == 9.0                                  # (20 - 0) / 2 capped at 9
    assert out[(1, 2)] == 0.0                                  # both want to export
    assert np.sum(net_exports(out, 4)) == pytest.approx(0.0)
    island = settle_ties(req, ties, 9.0, [False, True, False, False])
    assert all(island[(1, j)] == 0.0 for j in (0, 2, 3))
    assert island[(0, 2)] == 9.0


def test_islanding_hysteresis_holds_for_t_iso_min_steps():
    ctl = IslandingController(tau_iso=0.5, t_iso_min=4)
    states = [ctl.step(a) for a in [0.2, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.7, 0.7, 0.1]]
    assert states == [False, True, True, True, True, False, False, True, True, True]
    ctl = IslandingController(tau_iso=0.5, t_iso_min=4)
    states = [ctl.step(a) for a in [0.9, 0.1, 0.1, 0.1, 0.9, 0.9, 0.1]]
    assert states == [True, True, True, True, True, True, False]
    with pytest.raises(ValueError):
        IslandingController(t_iso_min=0)


def _snap(step, islanded, attack=False, cost=100.0, shed=0.0, vmin=0.98):
    return Snapshot(step, islanded, attack, cost, shed, vmin, 1.0, 1.02, 50.0, 50.0, 0.0, 1.0)


def test_event_tracker_statistics():
    tr = IslandingEventTracker([[1], [0]], dt_h=0.5)
    # MG0 islands at step 1 for 4 steps under attack, shedding 2 MW; MG1 joins for one step
    seq = [(False, False), (True, False), (True, True), (True, False), (True, False),
           (False, False), (False, False)]
    for t, (i0, i1) in enumerate(seq):
        tr.record([_snap(t, i0, attack=(t == 1), shed=2.0 if i0 else 0.0, cost=120 if i0 else 100),
                   _snap(t, i1, cost=105 if i0 else 100, vmin=0.95 if i0 else 0.99)])
    tr.close(len(seq))
    st = tr.statistics()
    assert st["events"] == 2                    # MG0's and MG1's
    ev0 = next(e for e in tr.events if e.mg == 0)
    assert (ev0.start, ev0.end, ev0.duration) == (1, 5, 4) and ev0.attack_triggered
    assert st["shed_energy_mwh"] == pytest.approx(4 * 2.0 * 0.5)
    assert st["neighbour_vm_min"] == pytest.approx(0.95)
    assert 0 < st["neighbour_co_island_rate"] <= 1
    assert st["attack_triggered_fraction"] == pytest.approx(0.5)


def test_event_tracker_accumulates_over_episodes_and_counts_open_events():
    tr = IslandingEventTracker([[1], [0]], dt_h=0.5)
    for _ in range(3):
        tr.new_episode()
        for t in range(6):
            tr.record([_snap(t, 1 <= t <= 4, attack=(t == 1)), _snap(t, False)])
        tr.close(6)
    st = tr.statistics()
    assert st["events"] == 3 and st["open_events"] == 0
    assert sorted({e.episode for e in tr.events}) == [0, 1, 2]
    assert st["attack_triggered_fraction"] == 1.0 and st["median_duration"] == 4
    tr.new_episode()                              # one open mid-episode: counted so far
    for t in range(3):
        tr.record([_snap(t, t >= 1), _snap(t, False)])
    st = tr.statistics()
    assert st["events"] == 4 and st["open_events"] == 1
    assert max(e.duration for e in tr.events) == 4        # the open one is not closed yet
    tr.new_episode()                              # a new episode closes it where it was seen
    assert tr.statistics()["events"] == 4 and tr.statistics()["open_events"] == 0
    assert tr.events[-1].duration == 2
    tr.clear()
    st = tr.statistics()
    assert st["events"] == 0 and st["shed_energy_mwh"] == 0.0
    # per-event figures of no events are undefined, not 0 (a mean over runs must skip them)
    assert np.isnan(st["mean_duration"]) and np.isnan(st["attack_triggered_fraction"])
