"""AC and DC power flow against pypower on MATPOWER's data; Q limits; divergence reporting."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import matpower_case, to_ppc
from pypower.api import ppoption, rundcpf, runpf

from gridopt import ACPowerFlow, Network, idx, load_case, run_ac_pf, run_dc_pf

TIGHT = ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-12, PF_MAX_IT=30)


@pytest.mark.parametrize("name", ["case14", "case30", "case57", "case118", "case300"])
def test_ac_pf_equals_pypower(name):
    case = matpower_case(name)
    ours = run_ac_pf(case, tol=1e-12, max_iter=30)
    ref, ok = runpf(to_ppc(case), TIGHT)
    assert ours.converged and ok
    assert np.max(np.abs(ours.vm - ref["bus"][:, idx.VM])) < 1e-8
    assert np.max(np.abs(ours.va_deg - ref["bus"][:, idx.VA])) < 1e-6
    assert np.max(np.abs(ours.pg - ref["gen"][:, idx.PG])) < 1e-6
    assert np.max(np.abs(ours.qg - ref["gen"][:, idx.QG])) < 1e-6
    assert np.max(np.abs(ours.pf - ref["branch"][:, 13])) < 1e-6
    assert np.max(np.abs(ours.qt - ref["branch"][:, 16])) < 1e-6


@pytest.mark.parametrize("name", ["case30", "case118", "case300"])
@pytest.mark.parametrize("enforce", [False, True])
def test_the_one_shot_loop_gives_the_compiled_answer(name, enforce, monkeypatch):
    """``compiled=False`` (numpy's loop and SuperLU, what ``brfed pf`` runs) and the compiled
    loop: the same iterations, the same answer to round-off; the one-shot call neither enters
    the compiled loop nor leaves a cached solver behind."""
    from gridopt import fastnewton, powerflow

    net = Network(matpower_case(name))

    def refuse(*args):
        raise AssertionError("compiled=False entered the compiled Newton loop")
    with monkeypatch.context() as m:
        m.setattr(fastnewton, "newton", refuse)
        slow = run_ac_pf(net, enforce_q_limits=enforce, tol=1e-10, compiled=False)
    assert net not in powerflow._CACHE
    fast = run_ac_pf(net, enforce_q_limits=enforce, tol=1e-10)
    solver, _ = powerflow.cached_power_flow(net)
    assert all(nr.lu is not None and nr.fallbacks == 0 for nr in solver._nr.values())
    assert fast.converged and slow.converged and fast.iterations == slow.iterations
    assert np.array_equal(fast.q_limited, slow.q_limited)
    for a in ("vm", "va_deg", "pg", "qg", "pf", "qt"):
        assert np.max(np.abs(getattr(fast, a) - getattr(slow, a))) < 1e-9, a


def test_default_tolerance_is_runpf_and_bundled_cases_converge():
    for name in ("case30", "case118"):
        res = run_ac_pf(load_case(name))
        assert res.converged and res.mismatch <= 1e-8 and res.iterations <= 6


def test_renumbered_buses_and_outages_match_pypower():
    case = matpower_case("case57").copy()
    new = {int(b): 1000 + 7 * int(b) for b in case.bus[:, 0]}   # gaps and large numbers
    case.bus[:, 0] = [new[int(b)] for b in case.bus[:, 0]]
    case.gen[:, 0] = [new[int(b)] for b in case.gen[:, 0]]
    case.branch[:, 0] = [new[int(b)] for b in case.branch[:, 0]]
    case.branch[:, 1] = [new[int(b)] for b in case.branch[:, 1]]
    case.branch[[5, 40], 10] = 0
    case.gen[3, 7] = 0
    ours = run_ac_pf(case, tol=1e-12, max_iter=30)
    ref, ok = runpf(to_ppc(case), TIGHT)
    assert ok and ours.converged
    assert np.max(np.abs(ours.vm - ref["bus"][:, idx.VM])) < 1e-8
    assert ours.pg[3] == 0 and ours.pf[5] == 0


@pytest.mark.parametrize("name", ["case14", "case118", "case300"])
def test_q_limit_enforcement_leaves_every_generator_within_limits(name):
    case = matpower_case(name)
    plain = run_ac_pf(case, tol=1e-10, max_iter=30)
    g = case.gen
    on = g[:, idx.GEN_STATUS] > 0
    violated = on & ((plain.qg > g[:, idx.QMAX] + 1e-6) | (plain.qg < g[:, idx.QMIN] - 1e-6))
    assert violated.any(), "the case should violate Q limits without enforcement"
    res = run_ac_pf(case, enforce_q_limits=True, tol=1e-10, max_iter=30)
    assert res.converged and res.q_limited.size >= 1
    inside = (res.qg <= g[:, idx.QMAX] + 1e-6) & (res.qg >= g[:, idx.QMIN] - 1e-6)
    assert np.all(inside[on])
    at_limit = np.isclose(res.qg[res.q_limited], g[res.q_limited, idx.QMAX]) | \
        np.isclose(res.qg[res.q_limited], g[res.q_limited, idx.QMIN])
    assert np.all(at_limit)
    # the bus power balance closes with the reported generator outputs
    net = Network(case)
    ybus, _, _ = net.admittance()
    s = res.v * np.conj(ybus @ res.v) * case.base_mva
    gen_bus = case.bus_index(g[:, idx.GEN_BUS])
    pinj = np.bincount(gen_bus, res.pg, case.n_bus) - case.bus[:, idx.PD]
    qinj = np.bincount(gen_bus, res.qg, case.n_bus) - case.bus[:, idx.QD]
    assert np.max(np.abs(s.real - pinj)) < 1e-6 and np.max(np.abs(s.imag - qinj)) < 1e-6


def test_divergence_is_reported_not_raised():
    case = load_case("case30")
    case.bus[:, idx.PD] *= 6
    case.bus[:, idx.QD] *= 6
    res = run_ac_pf(case)
    assert not res.converged
    assert res.mismatch > 1e-8 and np.isfinite(res.iterations)


def test_reused_solver_matches_fresh_solves_after_reactance_changes(rng):
    case = matpower_case("case118")
    net = Network(case)
    pf = ACPowerFlow(net)
    for _ in range(3):
        dx = {int(r): float(rng.uniform(-0.2, 0.2)) for r in rng.choice(186, 10, replace=False)}
        x = net.reactances(dx)
        ours = pf.solve(x=x, tol=1e-12, max_iter=30)
        changed = case.copy()
        for r, v in dx.items():
            changed.branch[r, idx.BR_X] *= 1 + v
        ref, ok = runpf(to_ppc(changed), TIGHT)
        assert ok and np.max(np.abs(ours.vm - ref["bus"][:, idx.VM])) < 1e-8


@pytest.mark.parametrize("name", ["case14", "case118", "case300"])
def test_dc_pf_equals_pypower(name):
    case = matpower_case(name)
    ours = run_dc_pf(case)
    ref, ok = rundcpf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    assert ok
    assert np.max(np.abs(ours.va_deg - ref["bus"][:, idx.VA])) < 1e-8
    assert np.max(np.abs(ours.pf - ref["branch"][:, 13])) < 1e-8
    assert np.max(np.abs(ours.pg - ref["gen"][:, idx.PG])) < 1e-8


# ------------------------------------------------------------------ regressions (review)
def test_infinite_q_limits_split_like_matpower():
    case = load_case("case30")
    case.gen[1, idx.QMAX] = np.inf
    res = run_ac_pf(case)
    assert res.converged and np.all(np.isfinite(res.qg))
    big = matpower_case("case1354pegase")
    assert np.isinf(big.gen[:, idx.QMAX]).any()
    out = run_ac_pf(big, enforce_q_limits=True, max_iter=30)
    assert out.converged and np.all(np.isfinite(out.qg)) and out.q_limited.size > 0


def test_all_generators_at_q_limits_is_a_reported_failure():
    res = run_ac_pf(matpower_case("case4gs"), enforce_q_limits=True)
    assert not res.converged and res.q_limit_infeasible


def test_moving_the_slack_for_q_limits_keeps_the_original_reference_angle():
    case = matpower_case("case14")
    res = run_ac_pf(case, enforce_q_limits=True, tol=1e-10)
    assert res.slack_bus != 1                    # the reference generator hit its limit
    assert res.va_deg[0] == pytest.approx(case.bus[0, idx.VA], abs=1e-12)


# ------------------------------------------------------------------ bad and extreme data
@pytest.mark.parametrize("what", ["VM", "VG"])
@pytest.mark.parametrize("compiled", [True, False])
def test_zero_voltage_magnitude_is_a_reported_failure_in_both_newton_loops(what, compiled,
                                                                           monkeypatch):
    """VM = 0 at a PQ bus or VG = 0 at a generator: MATPOWER's Jacobian divides by |V| there;
    ours has a zero column, a refused pivot and SuperLU's 'singular': no ZeroDivisionError,
    no NaN, a non-converged result with the start's finite voltages."""
    import warnings

    from gridopt import fastnewton

    case = load_case("case118")
    if what == "VM":
        case.bus[np.flatnonzero(case.bus[:, idx.BUS_TYPE] == idx.PQ)[0], idx.VM] = 0.0
    else:
        case.gen[3, idx.VG] = 0.0
    statuses = []
    if fastnewton.newton is not None:
        kernel = fastnewton.newton

        def spy(*args):
            out = kernel(*args)
            statuses.append(out[0])
            return out
        monkeypatch.setattr(fastnewton, "newton", spy)
    pf = ACPowerFlow(Network(case))
    pf._solver(pf.net.bus_types).compiled_loop = compiled
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no division-by-zero warning either
        res = pf.solve()
    assert not res.converged and np.isfinite(res.mismatch) and res.mismatch > 1e-8
    assert np.all(np.isfinite(res.vm)) and np.all(np.isfinite(res.va_deg))
    assert np.all(np.isfinite(res.pf)) and np.all(np.isfinite(res.pg))
    if compiled and fastnewton.newton is not None:
        assert statuses == [fastnewton.NEEDS_PIVOTING]     # the kernel handed over, alive


def test_non_finite_start_and_overflow_keep_the_last_finite_iterate():
    case = load_case("case30")
    pf = ACPowerFlow(Network(case))
    pd, qd = pf.net.loads()
    bad = pd.copy()
    bad[4] = np.inf
    res = pf.solve(pd=bad, qd=qd)
    assert not res.converged and res.mismatch == np.inf and np.all(np.isfinite(res.vm))
    huge = pd.copy()
    huge[4] = 1e300                              # the first step overflows
    for compiled in (True, False):
        pf._solver(pf.net.bus_types).compiled_loop = compiled
        res = pf.solve(pd=huge, qd=qd)
        assert not res.converged and np.isfinite(res.mismatch) and res.mismatch >= 1e299
        assert np.all(np.isfinite(res.vm)) and np.all(np.isfinite(res.va_deg))


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_dc_pf_with_two_reference_buses_is_matpowers_and_balances_every_bus(name):
    """MATPOWER's dcpf keeps every reference angle fixed and each reference bus's first
    generator takes its bus's imbalance (before: one reference, a KCL error of ~1.5 GW)."""
    case = matpower_case(name)
    gen_bus = case.bus_index(case.gen[:, idx.GEN_BUS])
    case.bus[gen_bus[3], idx.BUS_TYPE] = idx.REF
    assert np.count_nonzero(case.bus[:, idx.BUS_TYPE] == idx.REF) == 2
    ours = run_dc_pf(case)
    ref, ok = rundcpf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    assert ok
    assert np.max(np.abs(ours.va_deg - ref["bus"][:, idx.VA])) < 1e-8
    assert np.max(np.abs(ours.pf - ref["branch"][:, 13])) < 1e-8
    assert np.max(np.abs(ours.pg - ref["gen"][:, idx.PG])) < 1e-8
    net = Network(case)
    bbus, _, pbusinj, _ = net.dc_matrices()
    flow_out = (bbus @ np.deg2rad(ours.va_deg) + pbusinj) * case.base_mva
    inj = np.bincount(gen_bus, ours.pg, case.n_bus) - case.bus[:, idx.PD] - case.bus[:, idx.GS]
    assert np.max(np.abs(flow_out - inj)) < 1e-8


def test_dc_pf_island_without_a_reference_is_a_network_error():
    from gridopt import NetworkError

    case = load_case("case30")
    case.branch[33, idx.BR_STATUS] = 0           # 25-26: bus 26 is left alone
    with pytest.raises(NetworkError, match="without a reference bus.*26"):
        run_dc_pf(case)
    ac = run_ac_pf(case)                         # the AC flow reports it instead
    assert not ac.converged and np.all(np.isfinite(ac.vm))
    case.bus[25, idx.BUS_TYPE] = idx.NONE        # isolated: out of the power flow
    res = run_dc_pf(case)
    assert np.all(np.isfinite(res.va_deg)) and run_ac_pf(case).converged


def test_dc_pf_that_overflows_is_a_network_error():
    from gridopt import NetworkError

    case = load_case("case30")
    case.branch[15, idx.TAP] = 1e308             # a valid number; the susceptance vanishes
    with pytest.raises(NetworkError, match="no finite solution"):
        run_dc_pf(case)
    net = Network(load_case("case30"))
    with pytest.raises(NetworkError, match="NaN or Inf"):
        run_dc_pf(net, pd=np.full(30, np.nan))


def test_case2869pegase_stays_in_the_compiled_loop_and_equals_pypower():
    """The first Newton step from the case's voltages raises the mismatch; the step is exact
    (as SuperLU's would be), so the compiled loop takes it instead of handing the solve over to
    the Python/SuperLU loop (once 19-56 ms against ~7)."""
    case = matpower_case("case2869pegase")
    pf = ACPowerFlow(Network(case))
    ours = pf.solve(tol=1e-10, max_iter=30)
    assert ours.converged
    assert sum(nr.fallbacks for nr in pf._nr.values()) == 0
    # 1e-12 is below what pypower reaches on 2869 buses in double precision
    ref, ok = runpf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-10, PF_MAX_IT=30))
    assert ok
    assert np.max(np.abs(ours.vm - ref["bus"][:, idx.VM])) < 1e-8
    assert np.max(np.abs(ours.va_deg - ref["bus"][:, idx.VA])) < 1e-6


def test_run_ac_pf_on_a_network_builds_the_newton_layout_once(monkeypatch):
    from gridopt import powerflow
    built = []
    original = powerflow.NewtonRaphson.__init__

    def counting(self, *args, **kwargs):
        built.append(1)
        original(self, *args, **kwargs)
    monkeypatch.setattr(powerflow.NewtonRaphson, "__init__", counting)
    net = Network(load_case("case118"))
    first = run_ac_pf(net)
    again = [run_ac_pf(net) for _ in range(3)]
    assert len(built) == 1
    for res in again:
        np.testing.assert_array_equal(res.v, first.v)
    # Q-limit enforcement switches bus types: a second layout, also kept
    run_ac_pf(net, enforce_q_limits=True)
    n_after = len(built)
    run_ac_pf(net, enforce_q_limits=True)
    assert len(built) == n_after


def test_run_ac_pf_on_an_edited_network_never_uses_a_stale_solver():
    """The cached solver is keyed on the network's arrays: an edited reactance (or shunt, or
    bus type) gives the answer of a fresh solver, not the cached one's."""
    net = Network(load_case("case118"))
    before = run_ac_pf(net)
    net.x0[5] *= 3.0
    net.ysh[10] += 0.2j
    edited = run_ac_pf(net)
    fresh = ACPowerFlow(net).solve()
    assert np.max(np.abs(edited.v - before.v)) > 1e-4
    np.testing.assert_allclose(edited.v, fresh.v, atol=1e-12)


def test_a_network_with_a_cached_solver_pickles_and_copies_without_it():
    import copy
    import pickle

    from gridopt import powerflow
    net = Network(load_case("case30"))
    first = run_ac_pf(net)
    for other in (copy.deepcopy(net), pickle.loads(pickle.dumps(net))):
        assert other not in powerflow._CACHE
        np.testing.assert_allclose(run_ac_pf(other).v, first.v, atol=1e-12)
