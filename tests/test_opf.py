"""OPF: MATPOWER's optima, peers on the same data, parameters that act exactly like changed
data, no recompilation on re-solve, devices, soft constraints, typed failures, the AC check."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from conftest import matpower_case, rel, to_ppc
from pypower.api import ppoption, rundcopf

from gridopt import (
    DCOPF,
    SOCPOPF,
    BESUnit,
    DFactsLine,
    NetworkError,
    OPFInfeasibleError,
    idx,
    load_case,
)
from gridopt.opf.accheck import ac_check

MATPOWER_DC = {"case30": 565.205966, "case118": 125947.881418}
MATPOWER_AC = {"case30": 576.892336, "case118": 129660.696432}


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_dc_opf_equals_matpower(name):
    res = DCOPF(load_case(name)).solve(ac_check=False)
    assert res.status == "optimal"
    assert rel(res.objective, MATPOWER_DC[name]) < 1e-6
    assert res.penalty < 1e-6 and res.shed_total_mw == 0


@pytest.mark.parametrize("name", ["case9", "case30", "case57", "case118", "case300", "case30pwl",
                                  "case24_ieee_rts"])
def test_dc_opf_equals_pypower_on_the_same_data(name):
    case = matpower_case(name)
    opf = DCOPF(case)
    ours = opf.solve(ac_check=False)
    ref = rundcopf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    assert ref["success"]
    assert rel(ours.objective, ref["f"]) < 1e-6
    # strictly convex: the dispatch is unique (LP costs: not); case300's tiny quadratic
    # coefficients leave nearly flat directions, where only the objective is well defined
    if opf.solver == "OSQP" and name != "case300":
        assert np.max(np.abs(ours.pg - ref["gen"][:, idx.PG])) < 5e-3


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_dc_opf_equals_pandapower_on_the_same_data(name):
    import pandapower as pp
    from pandapower.converter.pypower import from_ppc

    case = load_case(name)
    net = from_ppc(to_ppc(case), f_hz=60, validate_conversion=False)
    pp.rundcopp(net)
    assert rel(DCOPF(case).solve(ac_check=False).objective, net.res_cost) < 1e-6


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_socp_is_a_tight_lower_bound_on_matpowers_ac_opf(name):
    res = SOCPOPF(load_case(name)).solve(ac_check=False)
    assert res.status == "optimal"
    gap = (MATPOWER_AC[name] - res.objective) / MATPOWER_AC[name]
    assert 0 <= gap < 0.01
    assert gap > 0.001          # a relaxation, not the AC optimum (SOCWR: 0.57% / 0.25%)


def _forbid_recompilation(monkeypatch, *, direct: bool):
    """Make any canonicalisation fail; on the direct path cvxpy must not be entered at all."""
    from cvxpy.reductions.dcp2cone.cone_matrix_stuffing import ConeMatrixStuffing
    from cvxpy.reductions.dcp2cone.dcp2cone import Dcp2Cone

    def boom(*a, **k):
        raise AssertionError("recompiled")
    monkeypatch.setattr(ConeMatrixStuffing, "apply", boom)
    monkeypatch.setattr(Dcp2Cone, "apply", boom)
    if direct:
        monkeypatch.setattr(cp.Problem, "get_problem_data", boom)
        monkeypatch.setattr(cp.Problem, "solve", boom)


@pytest.mark.parametrize("cls, solver", [(DCOPF, "OSQP"), (DCOPF, "CLARABEL"),
                                         (SOCPOPF, "CLARABEL"), (DCOPF, "SCS")])
def test_resolve_with_new_parameters_does_not_recompile(cls, solver, monkeypatch):
    case = load_case("case30")
    opf = cls(case, dfacts=[5, 12], bes=[BESUnit(10, 10, 3)], boundary_bus=22, solver=solver)
    first = opf.solve(ac_check=False)
    _forbid_recompilation(monkeypatch, direct=solver != "SCS")
    second = opf.solve(dx=[0.2, -0.2], pd_mw=case.bus[:, idx.PD] * 1.05, bes_mw=[2.0],
                       export_mw=4.0, ac_check=False)
    assert second.objective > first.objective + 1.0
    assert (opf.compiled.fallback_reason is None) == (solver != "SCS")


@pytest.mark.parametrize("cls, solver", [(DCOPF, "OSQP"), (DCOPF, "CLARABEL"),
                                         (SOCPOPF, "CLARABEL")])
def test_parameters_act_exactly_like_changed_case_data(cls, solver, rng):
    """Re-solves with new dx and loads (the persistent solver updated in place, only the
    entries a parameter moves sent) equal problems built from the changed case. Branches 6
    and 10 are rated below their uncongested flows so that the reactances move the optimum."""
    case = load_case("case30")
    case.branch[[5, 9], idx.RATE_A] = 20.0
    rows = [5, 10, 15, 28, 36]
    opf = cls(case, dfacts=[DFactsLine(r, -0.3, 0.3) for r in rows], solver=solver)
    opf.solve(ac_check=False)                     # the solver object exists from here on
    for _ in range(2):
        dx = rng.uniform(-0.3, 0.3, len(rows))
        pd = case.bus[:, idx.PD] * rng.uniform(0.9, 1.1, case.n_bus)
        qd = case.bus[:, idx.QD] * rng.uniform(0.9, 1.1, case.n_bus)
        got = opf.solve(dx=dx, pd_mw=pd, qd_mvar=qd, ac_check=False)
        changed = case.copy()
        changed.branch[np.array(rows) - 1, idx.BR_X] *= 1 + dx
        changed.bus[:, idx.PD], changed.bus[:, idx.QD] = pd, qd
        fresh = cls(changed, solver=solver).solve(ac_check=False)
        assert rel(got.objective, fresh.objective) < 1e-6
        assert np.allclose(got.pg, fresh.pg, atol=1e-3)


def test_clarabel_repeats_an_undecided_solve_with_refinement_and_restores_the_fast_setting():
    case = load_case("case30")
    opf = DCOPF(case, solver="CLARABEL", solver_settings={"max_iter": 2})
    out = opf.compiled.solve()
    assert out.refined and out.status == cp.USER_LIMIT
    assert opf.compiled._clarabel.get_settings().iterative_refinement_enable is False
    decided = DCOPF(case, solver="CLARABEL").compiled.solve()
    assert decided.status == cp.OPTIMAL and decided.refined is False
    chosen = DCOPF(case, solver="CLARABEL",
                   solver_settings={"max_iter": 2, "iterative_refinement_enable": False})
    assert chosen.compiled.solve().refined is False     # the caller's choice is left alone


def test_islanding_removes_upstream_import_and_sheds_what_supply_cannot_cover():
    case = load_case("case30")
    opf = DCOPF(case)
    normal = opf.solve(ac_check=False)
    assert normal.pg[0] > 1.0                     # the slack-bus generator imports
    pd = case.bus[:, idx.PD] * 1.35               # beyond local capacity once islanded
    island = opf.solve(pd_mw=pd, islanded=True)
    assert island.pg[0] == 0.0
    local_cap = case.gen[1:, idx.PMAX].sum()
    # shedding covers exactly the supply deficit (line overloads are cheaper than shedding)
    assert island.shed_total_mw == pytest.approx(pd.sum() - local_cap, rel=1e-3)
    assert island.pg.sum() + island.shed_total_mw == pytest.approx(pd.sum(), rel=1e-6)
    assert np.all(island.shed_mw <= pd + 1e-9)
    assert island.penalty > 0
    # the AC check runs without the upstream generator: a local unit is the slack
    assert island.ac_check.converged
    assert island.ac_check.slack_bus != int(case.bus[0, idx.BUS_I])


def test_bes_setpoint_honoured_when_feasible_and_moved_when_not():
    case = load_case("case30")
    units = [BESUnit(10, 10, 3), BESUnit(20, 12, 3), BESUnit(25, 8, 3)]
    opf = DCOPF(case, bes=units, dt_h=0.5)
    ok = opf.solve(bes_mw=[1.5, -2.0, 3.0], soc_mwh=[5, 6, 4])
    assert np.allclose(ok.bes.p_mw, [1.5, -2.0, 3.0], atol=1e-6)
    assert np.allclose(ok.bes.deviation_mw, 0)
    # unit 3 nearly empty: asking 3 MW for half an hour would go below soc_min = 0.8 MWh
    low = opf.solve(bes_mw=[0.0, 0.0, 3.0], soc_mwh=[5, 6, 1.2])
    e_min = 0.1 * 8
    assert low.bes.soc_next_mwh[2] == pytest.approx(e_min, abs=1e-6)
    assert low.bes.p_mw[2] == pytest.approx((1.2 - e_min) * 0.95 / 0.5, abs=1e-5)
    assert low.bes.deviation_mw[2] < -1.0
    # eq:bes holds for every unit
    b = low.bes
    step = 0.5 * (0.95 * b.charge_mw - b.discharge_mw / 0.95)
    assert np.allclose(b.soc_next_mwh, b.soc_mwh + step)
    # the balance includes the battery output
    assert low.pg.sum() + b.p_mw.sum() == pytest.approx(case.bus[:, idx.PD].sum(), rel=1e-6)


def test_export_is_a_load_at_the_boundary_bus():
    case = load_case("case30")
    opf = DCOPF(case, boundary_bus=22)
    base = opf.solve(ac_check=False)
    more = opf.solve(export_mw=10.0, ac_check=False)
    assert more.pg.sum() == pytest.approx(base.pg.sum() + 10.0, rel=1e-6)
    imp = opf.solve(export_mw=-10.0, ac_check=False)
    assert imp.pg.sum() == pytest.approx(base.pg.sum() - 10.0, rel=1e-6)


def test_soft_line_limit_reports_the_slack_it_needs():
    case = load_case("case30")
    # branch 38 (27-30) and 39 (29-30) are the only paths to bus 30: make them too small
    case.branch[[37, 38], idx.RATE_A] = 3.0
    res = DCOPF(case).solve(ac_check=False)
    need = case.bus[29, idx.PD] - 2 * 3.0          # bus 30's load minus what both lines carry
    assert res.shed_total_mw == 0                  # overloading is cheaper than shedding
    assert res.line_slack_mw[[37, 38]].sum() == pytest.approx(need, rel=1e-4)
    assert res.penalty > 0 and np.count_nonzero(res.line_slack_mw) == 2


def test_infeasible_minimum_generation_names_the_family():
    case = load_case("case30")
    case.gen[:, idx.PMIN] = case.gen[:, idx.PMAX] * 0.9
    with pytest.raises(OPFInfeasibleError) as err:
        DCOPF(case).solve(ac_check=False)
    assert err.value.family == "generator limits"


def test_bad_inputs_are_typed_errors():
    case = load_case("case30")
    opf = DCOPF(case, dfacts=[DFactsLine(5, -0.2, 0.2)], bes=[BESUnit(10, 10, 3)])
    with pytest.raises(NetworkError, match="pd_mw has 3 entries"):
        opf.solve(pd_mw=[1, 2, 3])
    with pytest.raises(NetworkError, match="NaN"):
        opf.solve(dx=[np.nan])
    with pytest.raises(NetworkError, match="outside"):
        opf.solve(dx=[0.5])
    with pytest.raises(NetworkError, match="no D-FACTS device"):
        opf.solve(dx={7: 0.1})
    with pytest.raises(NetworkError, match="no boundary bus"):
        opf.solve(export_mw=3.0)
    with pytest.raises(NetworkError, match="state of charge"):
        opf.solve(soc_mwh=[11.0])
    with pytest.raises(NetworkError, match="out of service|does not exist"):
        DCOPF(case, dfacts=[500])


def test_ac_check_reports_voltages_loadings_losses_and_violations():
    case = load_case("case30")
    opf = DCOPF(case)
    res = opf.solve()
    ac = res.ac_check
    assert ac.converged and ac.losses_mw > 0
    assert ac.slack_shift_mw == pytest.approx(ac.losses_mw, rel=0.2)   # DC ignores losses
    assert ac.vm_min == pytest.approx(ac.vm.min()) and ac.vm_max == pytest.approx(ac.vm.max())
    over = [v for v in ac.violations if v.kind == "overload"]
    assert all(v.value > 100 for v in over)
    assert {v.element for v in over} == {f"branch {r + 1}" for r in
                                         np.flatnonzero(np.nan_to_num(ac.loading_pct) > 100)}
    # an AC check that runs out of iterations is an outcome, not an exception
    bad = ac_check(opf, res, max_iter=1)
    assert not bad.converged and bad.mismatch > 1e-8


def _same_check(a, b) -> None:
    """Two ACCheck objects hold the same numbers to the last bit."""
    import dataclasses
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y, equal_nan=True), f.name
        elif isinstance(x, float) and np.isnan(x):
            assert np.isnan(y), f.name
        else:
            assert x == y, (f.name, x, y)


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_ac_check_fast_path_equals_the_general_power_flow(name, rng):
    """ac_check's reduced power flow (cached layouts, no result arrays) gives exactly the
    general path's numbers: connected and islanded, cold and warm, D-FACTS moved, loads
    and export overridden, BES at work, and an unconverged check."""
    case = load_case(name)
    net_rows = np.flatnonzero(case.branch[:, idx.BR_STATUS] > 0)
    dfacts = [DFactsLine(int(r) + 1) for r in net_rows[[2, 5, 9]]]
    pd_bus = int(case.bus_numbers[np.argmax(case.bus[:, idx.PD])])
    opf = DCOPF(case, dfacts=dfacts, bes=[BESUnit(pd_bus, 10.0, 3.0)],
                boundary_bus=int(case.bus_numbers[-1]), solver="CLARABEL")
    v_warm = None
    pd0, qd0 = case.bus[:, idx.PD], case.bus[:, idx.QD]
    for k in range(8):
        islanded = k % 2 == 1
        res = opf.solve(dx=rng.uniform(-0.2, 0.2, 3), bes_mw=[rng.uniform(-3, 3)],
                        export_mw=float(rng.uniform(-5, 5)), islanded=islanded,
                        ac_check=False)
        scale = 1 + 0.05 * rng.standard_normal(pd0.size)
        kw = {} if k % 3 == 0 else {"pd_mw": pd0 * scale, "qd_mvar": qd0 * scale,
                                    "export_mw": float(rng.uniform(-5, 5))}
        fast = ac_check(opf, res, v0=v_warm, **kw)
        _same_check(fast, ac_check(opf, res, v0=v_warm, fast=False, **kw))
        v_warm = fast.v if k % 4 else None
    bad = ac_check(opf, res, max_iter=1)
    assert not bad.converged
    _same_check(bad, ac_check(opf, res, max_iter=1, fast=False))


def test_voltage_limits_are_the_case_buses_own_unless_a_band_is_given():
    """Per-bus VMIN/VMAX in the AC check (a scalar band cannot hold case30's 1.05 and 1.1
    p.u. upper limits), one band on every bus with ``v_band``, which the SOCP obeys too."""
    case = load_case("case30")
    case.bus[4, idx.VMAX] = 0.97            # bus 5 (at 0.98 p.u.): over its own limit
    case.bus[6, idx.VMIN] = 1.05            # bus 7: under its own limit
    ac = DCOPF(case).solve().ac_check
    assert ac.v_band is None
    np.testing.assert_array_equal(ac.vmax_limit, case.bus[:, idx.VMAX])
    found = {(v.kind, v.element): v.limit for v in ac.violations if v.kind != "overload"}
    assert found[("voltage_high", "bus 5")] == 0.97 and found[("voltage_low", "bus 7")] == 1.05
    vm = ac.vm
    expected = {f"bus {b}" for b in case.bus_numbers[(vm < case.bus[:, idx.VMIN])
                                                      | (vm > case.bus[:, idx.VMAX])]}
    assert {e for _, e in found} == expected
    band = DCOPF(case, v_band=(0.9, 1.2)).solve().ac_check
    assert band.v_band == (0.9, 1.2) and not [v for v in band.violations
                                              if v.kind.startswith("voltage")]
    # the SOCP's w bounds follow the band as well
    tight = SOCPOPF(load_case("case30"), v_band=(0.98, 1.02)).solve()
    assert tight.vm.min() >= 0.98 - 1e-4 and tight.vm.max() <= 1.02 + 1e-4
    for bad in ((1.1, 0.9), (0.0, 1.0), (0.9, float("inf")), (0.9,), "x"):
        with pytest.raises(NetworkError, match="v_band"):
            DCOPF(case, v_band=bad)


def test_socp_ac_check_uses_its_voltages_and_closes_the_gap():
    case = load_case("case118")
    socp, dc = SOCPOPF(case).solve().ac_check, DCOPF(case).solve().ac_check
    assert socp.converged and dc.converged
    # the DC dispatch leaves all losses to the slack; the SOCP one nearly none
    assert dc.slack_shift_mw == pytest.approx(dc.losses_mw, rel=0.15)
    assert abs(socp.slack_shift_mw) < 0.15 * socp.losses_mw


@pytest.mark.parametrize("name", ["case30", "case118"])
def test_osqp_fast_settings_are_exact_on_random_set_points(name, rng):
    """Loose ADMM + polishing (or refinement) must equal a tight interior-point solve."""
    case = load_case(name)
    devices = [DFactsLine(int(r)) for r in np.linspace(1, case.n_branch, 10, dtype=int)]
    fast = DCOPF(case, dfacts=devices)
    tight = DCOPF(case, dfacts=devices, solver="CLARABEL",
                  solver_settings={"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10})
    assert fast.solver == "OSQP"
    for _ in range(15):
        dx = rng.uniform(-0.2, 0.2, len(devices))
        pd = case.bus[:, idx.PD] * rng.uniform(0.9, 1.1, case.n_bus)
        a = fast.solve(dx=dx, pd_mw=pd, ac_check=False)
        b = tight.solve(dx=dx, pd_mw=pd, ac_check=False)
        assert rel(a.total_cost, b.total_cost) < 1e-8


# ------------------------------------------------------------------ regressions (review)
def test_infinite_reactive_limits_are_no_limits_in_the_socp():
    case = load_case("case30")
    ref = SOCPOPF(case).solve(ac_check=False)
    case.gen[2, idx.QMAX], case.gen[2, idx.QMIN] = np.inf, -np.inf
    res = SOCPOPF(case).solve(ac_check=False)
    assert res.shed_total_mw == 0 and res.penalty < 1e-3
    assert res.objective <= ref.objective + 1e-6 and rel(res.objective, ref.objective) < 1e-3


def test_zero_angle_limits_mean_no_limit():
    case = matpower_case("case_ACTIVSg200")
    assert np.all(case.branch[:, idx.ANGMIN] == 0) and np.all(case.branch[:, idx.ANGMAX] == 0)
    ours = DCOPF(case).solve(ac_check=False)
    ref = rundcopf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    assert rel(ours.objective, ref["f"]) < 1e-6
    assert SOCPOPF(case).solve(ac_check=False).status == "optimal"


def test_battery_never_charges_and_discharges_at_once():
    case = load_case("case30")
    opf = DCOPF(case, bes=[BESUnit(10, 10, 3)])
    # 8.6 of the 9 MWh ceiling: a 2 MW charge for half an hour does not fit
    res = opf.solve(bes_mw=[-2.0], soc_mwh=[8.6])
    b = res.bes
    assert b.discharge_mw[0] == pytest.approx(0.0, abs=1e-6)
    assert b.charge_mw[0] == pytest.approx((9.0 - 8.6) / (0.5 * 0.95), rel=1e-5)
    assert b.soc_next_mwh[0] == pytest.approx(9.0, abs=1e-6)


def test_isolated_buses_are_out_of_the_opf():
    case = load_case("case30")
    case.bus[25, idx.BUS_TYPE] = idx.NONE        # bus 26 isolated (its branch drops out)
    case.bus[25, idx.GS] = 2.0
    ours = DCOPF(case).solve()
    ref = rundcopf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    assert ref["success"] and rel(ours.objective, ref["f"]) < 1e-6
    assert ours.shed_total_mw == 0 and ours.penalty < 1e-6
    assert SOCPOPF(case).solve(ac_check=False).shed_total_mw == 0


def test_upstream_no_load_cost_is_not_charged_when_islanded():
    case = load_case("case30")
    case.gencost[0, 6] = 50.0                    # c0 of the slack-bus (upstream) generator
    opf = DCOPF(case)
    res = opf.solve(islanded=True, ac_check=False)
    assert res.generation_cost == pytest.approx(opf.costs.value(res.pg[opf.net.gen_rows])
                                                - 50.0)


def test_negative_load_at_a_load_bus_cannot_be_shed_for_profit():
    case = load_case("case30")
    pd = case.bus[:, idx.PD].copy()
    pd[1] = -5.0                                 # bus 2 turns into a net injection
    res = DCOPF(case).solve(pd_mw=pd, ac_check=False)
    assert res.shed_total_mw == 0 and res.penalty < 1e-6


# ------------------------------------------------------------------ bad and extreme data
def test_non_convex_costs_are_refused_naming_the_cost_row():
    from gridopt import OPFError
    case = load_case("case30")
    case.gencost[2, 4] = -0.01                   # c2 < 0
    with pytest.raises(OPFError, match="gencost row 3: negative quadratic"):
        DCOPF(case)
    cubic = load_case("case30")
    cubic.gencost = np.c_[cubic.gencost[:, :4], np.zeros(6), cubic.gencost[:, 4:]]
    cubic.gencost[:, 3] = 4
    cubic.gencost[4, 4] = 1e-4                   # a cubic term
    with pytest.raises(OPFError, match="gencost row 5: polynomial of degree 3"):
        DCOPF(cubic)
    pwl = matpower_case("case30pwl")
    pwl.gencost[1, 4:12] = [0, 0, 12, 240, 36, 600, 60, 800]   # slopes 20, 15, 8: concave
    with pytest.raises(OPFError, match="gencost row 2: piecewise-linear cost is not convex"):
        DCOPF(pwl)


@pytest.mark.parametrize("status", [cp.SOLVER_ERROR, cp.USER_LIMIT, cp.UNBOUNDED])
def test_a_failed_solve_is_an_opf_solver_error(status, monkeypatch):
    from gridopt import OPFSolverError
    from gridopt.opf.compiled import CompiledProblem, SolveOutcome
    opf = DCOPF(load_case("case30"))

    def failing(self):
        nan = {v.id: np.full(v.size, np.nan) for v in self.variables}
        return SolveOutcome(status, np.nan, nan, 0.0, 7, self.solver, message="stub")
    monkeypatch.setattr(CompiledProblem, "solve", failing)
    with pytest.raises(OPFSolverError) as err:
        opf.solve()
    assert err.value.status == status
    assert "7 iterations: stub" in str(err.value) and "suspect:" in str(err.value)


def test_an_exception_inside_the_solver_is_an_opf_solver_error_and_the_next_solve_recovers(
        monkeypatch):
    import osqp

    from gridopt import OPFSolverError
    opf = DCOPF(load_case("case30"))
    good = opf.solve(ac_check=False)

    def boom(self, *a, **k):
        raise osqp.OSQPException(1)
    with monkeypatch.context() as m:
        m.setattr(osqp.OSQP, "solve", boom)
        with pytest.raises(OPFSolverError, match="OSQP raised OSQPException") as err:
            opf.solve(ac_check=False)
        assert err.value.status == cp.SOLVER_ERROR
    again = opf.solve(ac_check=False)            # a fresh solver object, the same optimum
    assert rel(again.objective, good.objective) < 1e-9


def test_a_non_finite_solution_is_never_reported_optimal(monkeypatch):
    from gridopt import OPFSolverError
    from gridopt.opf.compiled import CompiledProblem
    opf = DCOPF(load_case("case30"))
    real = CompiledProblem._solve_osqp

    def poisoned(self, t0):
        out = real(self, t0)
        out.values[opf.v_pg.id][0] = np.nan
        out.finite = False
        return out
    monkeypatch.setattr(CompiledProblem, "_solve_osqp", poisoned)
    with pytest.raises(OPFSolverError, match="not finite"):
        opf.solve()


def test_bad_problem_data_reach_no_solver(monkeypatch):
    """Parameters the public API never lets through (they are checked) but that overflow in
    the data: a solver-error outcome, not an exception from inside OSQP."""
    opf = DCOPF(load_case("case30"))
    opf.compiled.set_value(opf.p_pd, np.full(30, 1e300))
    out = opf.compiled.solve()
    assert out.status == cp.SOLVER_ERROR and "cannot represent" in out.message


@pytest.mark.parametrize("lo, hi", [(-np.inf, np.inf), (-1e308, 1e308), (-360.0, 360.0),
                                    (0.0, 0.0), (-400.0, 500.0)])
def test_angle_limits_that_mean_no_limit(lo, hi):
    """MATPOWER: 0, -360/+360 and beyond are no limit; so are -Inf/+Inf (ours: the same, no
    OSQP failure on an infinite bound). ANGMIN = +Inf or ANGMAX = -Inf cannot be read."""
    base = DCOPF(load_case("case30")).solve(ac_check=False)
    case = load_case("case30")
    case.branch[:, idx.ANGMIN], case.branch[:, idx.ANGMAX] = lo, hi
    res = DCOPF(case).solve(ac_check=False)
    assert rel(res.objective, base.objective) < 1e-9
    assert SOCPOPF(case).solve(ac_check=False).status == "optimal"


def test_a_real_angle_limit_binds_as_in_pypower():
    case = load_case("case30")
    case.branch[:, idx.ANGMIN], case.branch[:, idx.ANGMAX] = -np.inf, np.inf
    case.branch[1, idx.ANGMAX] = 1.5             # 1-3 carries 2.35 degrees unconstrained
    res = DCOPF(case).solve(ac_check=False)
    ref = rundcopf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    assert ref["success"] and rel(res.objective, ref["f"]) < 1e-6
    assert res.va_deg[0] - res.va_deg[2] == pytest.approx(1.5, abs=1e-5)


def test_impossible_angle_limits_are_refused():
    from gridopt import CaseDataError, Network
    for col, value in ((idx.ANGMIN, np.inf), (idx.ANGMAX, -np.inf), (idx.ANGMIN, 1e308)):
        case = load_case("case30")
        case.branch[4, col] = value
        with pytest.raises(CaseDataError, match="ANGM"):
            Network(case)


def test_islanded_without_a_local_generator_is_a_network_error():
    case = load_case("case30")
    case.gen[1:, idx.GEN_STATUS] = 0             # only the upstream (slack-bus) unit is left
    opf = DCOPF(case)
    with pytest.raises(NetworkError, match="needs a local generator"):
        opf.solve(islanded=True)
    dc = opf.solve(islanded=True, ac_check=False)   # the DC answer: everything is shed
    assert dc.pg.sum() == 0 and dc.shed_total_mw == pytest.approx(case.bus[:, idx.PD].sum())


def test_pmin_above_pmax_is_a_generator_limit_problem_naming_the_generator():
    case = load_case("case30")
    case.gen[3, idx.PMIN] = case.gen[3, idx.PMAX] + 5.0
    opf = DCOPF(case)
    with pytest.raises(OPFInfeasibleError) as err:
        opf.solve()
    assert err.value.family == "generator limits"
    assert f"generator row 4 at bus {int(case.gen[3, 0])}" in str(err.value)
    up = load_case("case30")
    up.gen[0, idx.PMIN] = up.gen[0, idx.PMAX] + 1.0      # the upstream unit
    opf = DCOPF(up)
    with pytest.raises(OPFInfeasibleError, match="generator row 1 at bus 1"):
        opf.solve(ac_check=False)
    assert opf.solve(islanded=True, ac_check=False).pg[0] == 0.0   # disconnected: no conflict


def test_dc_opf_with_two_reference_buses_fixes_both_angles_as_matpower():
    case = load_case("case118")
    ref_row = int(case.bus_index(case.gen[20, idx.GEN_BUS])[0])
    case.bus[ref_row, idx.BUS_TYPE] = idx.REF
    res = DCOPF(case).solve(ac_check=False)
    ref = rundcopf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    assert ref["success"] and rel(res.objective, ref["f"]) < 1e-6
    assert res.va_deg[ref_row] == pytest.approx(case.bus[ref_row, idx.VA], abs=1e-9)


def test_unlimited_pmax_and_ratings_as_matpower():
    base = load_case("case30")
    ref = DCOPF(base).solve(ac_check=False).objective
    case = base.copy()
    case.gen[1, idx.PMAX] = np.inf               # case59 has one: VOLL stays finite
    opf = DCOPF(case)
    assert np.isfinite(opf.voll) and opf.solve(ac_check=False).status == "optimal"
    for rate in (np.inf, 1e10, 1e308):           # MATPOWER: >= 1e10 MVA is no limit
        rated = base.copy()
        rated.branch[:, idx.RATE_A] = rate
        free = base.copy()
        free.branch[:, idx.RATE_A] = 0.0
        assert rel(DCOPF(rated).solve(ac_check=False).objective,
                   DCOPF(free).solve(ac_check=False).objective) < 1e-9
    huge = base.copy()
    huge.gen[:, idx.PMAX] = 1e308                # as good as Inf
    assert DCOPF(huge).solve(ac_check=False).objective <= ref + 1e-6


@pytest.mark.parametrize("matrix, row, col, value, field", [
    ("bus", 7, idx.PD, 1e20, "PD"), ("bus", 4, idx.GS, -1e308, "GS"),
    ("gencost", 2, 5, 1e20, "COST"), ("gencost", 0, 4, 9.3e18, "COST"),
])
def test_data_beyond_the_solvers_range_name_the_row_and_field(matrix, row, col, value, field):
    from gridopt import CaseDataError
    case = load_case("case30")
    getattr(case, matrix)[row, col] = value
    with pytest.raises(CaseDataError, match=f"column {field}.*beyond what its solvers") as err:
        DCOPF(case)
    assert err.value.line == case.line_of(matrix, row) and err.value.field == f"mpc.{matrix}"


def test_the_build_memory_is_estimated_first_and_refused_beyond_the_limit(monkeypatch):
    from gridopt import Case, OPFError
    from gridopt.errors import OPFTooLargeError
    from gridopt.opf import compiled
    case = load_case("case30")
    with pytest.raises(OPFTooLargeError, match="memory_limit_gib") as err:
        DCOPF(case, memory_limit_gib=1e-4)
    assert err.value.estimate_bytes > err.value.limit_bytes == pytest.approx(1e-4 * 2 ** 30)
    monkeypatch.setenv(compiled.MEMORY_LIMIT_ENV, "0.0001")
    with pytest.raises(OPFTooLargeError):
        SOCPOPF(case)
    assert DCOPF(case, memory_limit_gib=1.0).solve(ac_check=False).status == "optimal"
    monkeypatch.setenv(compiled.MEMORY_LIMIT_ENV, "lots")
    with pytest.raises(OPFError, match="not a number"):
        DCOPF(case)
    monkeypatch.delenv(compiled.MEMORY_LIMIT_ENV)
    # thousands of isolated buses: variables that the objective never sees cost memory
    # linearly (the build once needed n^2 and refused this case)
    extra = np.tile(case.bus[-1], (25000, 1))
    extra[:, idx.BUS_I] = np.arange(1000, 26000)
    extra[:, idx.BUS_TYPE] = idx.NONE
    big = Case(name="isolated", base_mva=100.0, bus=np.r_[case.bus, extra], gen=case.gen,
               branch=case.branch, gencost=case.gencost)
    with pytest.raises(OPFTooLargeError, match="GiB"):
        DCOPF(big, memory_limit_gib=0.01)
    assert compiled.estimate_build_bytes(DCOPF(case).problem)[0] < 2 ** 30


def test_a_build_that_runs_out_of_memory_is_an_opf_too_large_error(monkeypatch):
    from gridopt.errors import OPFTooLargeError
    from gridopt.opf.compiled import CompiledProblem

    def exhausted(self):
        raise MemoryError
    monkeypatch.setattr(CompiledProblem, "_compile", exhausted)
    with pytest.raises(OPFTooLargeError, match="ran out of memory"):
        DCOPF(load_case("case30"))


def test_the_memory_estimate_tracks_what_a_build_takes():
    import tracemalloc

    import cvxpy as cp

    from gridopt.opf.compiled import CompiledProblem, estimate_build_bytes
    for cls, solver in ((DCOPF, "OSQP"), (SOCPOPF, "CLARABEL")):
        opf = cls(matpower_case("case300"))
        fresh = cp.Problem(opf.problem.objective, opf.problem.constraints)   # nothing cached
        need, n, m = estimate_build_bytes(fresh)
        tracemalloc.start()
        CompiledProblem(fresh, solver)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert 0.25 < peak / need < 4.0, (cls.__name__, peak, need)


def test_reading_the_tensors_takes_memory_linear_in_their_entries():
    """The tensors have n^2 and m (n + 1) rows; reading them once densified index arrays of
    that length (2 GB on case2869pegase). Their used rows grow like the non-zeros: the peak
    per non-zero must not grow with the case (30 to 1354 buses: n grows ~40x)."""
    import tracemalloc

    from gridopt.opf.compiled import CompiledProblem
    per_entry = {}
    for name in ("case30", "case118", "case300", "case1354pegase"):
        opf = DCOPF(matpower_case(name))         # cvxpy's own compilation is now cached
        tracemalloc.start()
        built = CompiledProblem(opf.problem, opf.solver)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        size = built._map.nnz + built.n + built.m
        per_entry[name] = peak / size
    assert max(per_entry.values()) < 3.0 * min(per_entry.values()), per_entry


def test_case2869pegase_re_solves_end_decisively_without_a_refined_repeat():
    """QDLDL's factorisation leaves half of these re-solves 'AlmostSolved' and repeated with
    refinement at Clarabel's static regularisation 1e-8; from CLARABEL_LARGE_ABOVE on, at
    CLARABEL_LARGE_STATIC_REG, each is solved in one attempt."""
    opf = DCOPF(matpower_case("case2869pegase"))
    assert opf.solver == "CLARABEL"
    rng = np.random.default_rng(0)
    pd0 = opf.pd0 * opf.base
    opf.solve(ac_check=False)
    for _ in range(4):
        pd = pd0 * (1 + 0.02 * rng.standard_normal(pd0.size))
        opf.solve(pd_mw=pd, ac_check=False)
        out = opf.compiled.solve()
        assert out.status == "optimal" and not out.refined, (out.status, out.iterations)


def test_case2869pegase_re_solves_with_new_dfacts_set_points_and_loads_are_reliable():
    """Issue: re-solves of the big cases with changed D-FACTS set-points and loads ended
    'NumericalError' (case9241pegase, 3 of 10) or needed a refined repeat (case2869pegase's
    10th of these, case9241pegase's 8 of 10) at Clarabel's static regularisation 1e-8; at
    CLARABEL_LARGE_STATIC_REG every one is 'optimal' at the first attempt and its objective
    is the one a fresh solver set up on the same data finds. The inputs are
    bench_bigcases.py's (12 D-FACTS lines, loads within 5 %, seed 0)."""
    from gridopt.opf.compiled import CLARABEL_LARGE_STATIC_REG
    case = matpower_case("case2869pegase")
    rows = np.linspace(1, case.n_branch, 12, dtype=int)
    devices = [DFactsLine(int(r), -0.2, 0.2) for r in rows]
    opf = DCOPF(case, dfacts=devices)
    fresh = DCOPF(case, dfacts=devices)
    assert opf.solver == "CLARABEL" and opf.compiled.n + opf.compiled.m >= 20000
    opf.solve(ac_check=False)
    assert opf.compiled._clarabel.get_settings().static_regularization_constant \
        == CLARABEL_LARGE_STATIC_REG
    rng = np.random.default_rng(0)
    pd0 = opf.pd0 * opf.base
    for k in range(10):
        dx = rng.uniform(-0.2, 0.2, len(devices))
        pd = pd0 * rng.uniform(0.95, 1.05, pd0.size)
        res = opf.solve(dx=dx, pd_mw=pd, ac_check=False)
        out = opf.compiled.last_outcome
        assert out.status == "optimal" and not out.refined, (k, out.status, out.iterations)
        if k % 3 == 0:                  # a solver set up afresh on these data
            fresh.compiled.reset_solver()
            ref = fresh.solve(dx=dx, pd_mw=pd, ac_check=False)
            # (the dispatch itself is not unique: linear costs leave a face of optima)
            assert res.total_cost == pytest.approx(ref.total_cost, rel=1e-9)


def test_a_bes_setpoint_beyond_the_power_limit_is_refused_not_solved():
    """Issue 12: 1e9 MW came back 'optimal' at 5.087 MW above the 3 MW limit (the deviation
    penalty wrecked the numerics); a set-point outside [-p_mw, p_mw] never reaches the solver."""
    opf = DCOPF(load_case("case30"), bes=[BESUnit(10, 10, 3)])
    for bad in (1e9, 3.01, -3.5):
        with pytest.raises(NetworkError, match=r"bus 10.*outside its range \[-3, 3\] MW"):
            opf.solve(bes_mw=[bad], ac_check=False)
    edge = opf.solve(bes_mw=[3.0], ac_check=False)
    assert edge.bes.p_mw[0] == pytest.approx(3.0, abs=1e-6)


@pytest.mark.parametrize("dt", [0.0, -1.0, float("nan"), float("inf")])
def test_the_step_length_must_be_positive_and_finite(dt):
    with pytest.raises(NetworkError, match="dt_h"):
        DCOPF(load_case("case30"), bes=[BESUnit(10, 10, 3)], dt_h=dt)


def test_an_export_beyond_generation_capacity_is_a_supply_shortfall():
    """Checked before any network constraint is blamed (and a DC OPF has no voltage limits)."""
    case = load_case("case30")
    opf = DCOPF(case, boundary_bus=22, bes=[BESUnit(10, 10, 3)])
    capacity = case.gen[:, idx.PMAX].sum() + 3.0
    with pytest.raises(OPFInfeasibleError) as exc:
        opf.solve(export_mw=capacity + 50.0, ac_check=False)
    assert exc.value.family == "supply shortfall"
    assert f"{capacity:.1f} MW" in str(exc.value) and "voltage" not in str(exc.value)
    # below the capacity the loads are shed and the export is served
    served = opf.solve(export_mw=capacity - 50.0, ac_check=False)
    assert served.shed_total_mw > 0
    assert "voltage" not in DCOPF(case)._diagnose_network()


def test_only_solvers_that_can_solve_the_problem_are_offered():
    from gridopt.opf.compiled import _installed_solvers, capable_solvers
    case = load_case("case30")
    dc, socp = DCOPF(case), SOCPOPF(case)
    installed = set(_installed_solvers())
    assert "OSQP" in capable_solvers(dc.problem) and "CLARABEL" in capable_solvers(socp.problem)
    assert "OSQP" not in capable_solvers(socp.problem)
    if "SCIPY" in installed:                 # scipy's LP solvers take no quadratic objective
        assert "SCIPY" not in capable_solvers(dc.problem)
        with pytest.raises(ValueError, match="SCIPY' cannot solve this problem.*OSQP"):
            DCOPF(case, solver="SCIPY")
    with pytest.raises(ValueError, match="OSQP' cannot solve this problem; installed solvers "
                                         "that can: .*CLARABEL"):
        SOCPOPF(case, solver="OSQP")


def test_the_compiled_build_keeps_memory_linear_in_the_non_zeros():
    """What a build keeps (CompiledProblem.stored_nbytes: maps, patterns, values, Clarabel's
    set-up data) per non-zero of the problem (map entries + variables + rows) stays bounded
    from case30 to case1354pegase (n grows ~40x): nothing of size n^2 or m n is stored.
    Deterministic: array sizes, not a timed or traced peak."""
    per_nnz = {}
    for name in ("case30", "case118", "case300", "case1354pegase"):
        case = load_case(name) if name in ("case30", "case118") else matpower_case(name)
        opf = DCOPF(case, solver="CLARABEL")
        opf.solve(ac_check=False)                 # Clarabel's set-up copy is stored too
        c = opf.compiled
        assert c.fallback_reason is None
        nnz = c._map.nnz + c.n + c.m
        per_nnz[name] = c.stored_nbytes() / nnz
    assert max(per_nnz.values()) < 1.5 * min(per_nnz.values()), per_nnz
    assert max(per_nnz.values()) < 200.0, per_nnz           # bytes per non-zero


def test_stacked_parameters_and_data_equal_the_straightforward_computation():
    """The compiled problem keeps its stacked parameter vector current as values are set (and
    slices the map's output); after re-solves with changed set-points it equals the vector
    gathered from every parameter's value, column-major, and the data equal the map's scipy
    product split at the cuts. The D-FACTS susceptances, computed on those lines only, equal
    ``Network.dc_susceptance`` on every line."""
    case = load_case("case30")
    bes = [BESUnit(bus=b, p_mw=5.0, e_mwh=10.0) for b in (4, 11)]
    opf = DCOPF(case, dfacts=[DFactsLine(r) for r in (5, 9, 20)], bes=bes, boundary_bus=3)
    c = opf.compiled
    rng = np.random.default_rng(0)
    pd0 = case.bus[:, idx.PD]
    for _ in range(4):
        dx = rng.uniform(-0.2, 0.2, 3)
        x = opf.set_parameters(dx=dx, pd_mw=pd0 * rng.uniform(0.8, 1.2, pd0.size),
                               bes_mw=rng.uniform(-5, 5, 2), soc_mwh=rng.uniform(2, 8, 2),
                               export_mw=float(rng.uniform(-5, 5)),
                               islanded=bool(rng.random() < 0.5))
        ref = np.zeros(c.n_param)
        ref[-1] = 1.0
        for start, stop, pid in c._param_slices:
            ref[start:stop] = c.values[pid].ravel(order="F")
        np.testing.assert_array_equal(c.param_vector(), ref)
        vec = c._map @ ref
        for got, want in zip(c.data_arrays(), np.split(vec, c._cuts[1:-1])):
            if np.ndim(got) == 0:                          # d
                assert got == want[0]
            elif got.size == c.m:                          # b: scattered onto its rows
                np.testing.assert_array_equal(got[c._b_pos], want)
            else:
                np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(c.value(opf.p_bd),
                                      opf.net.dc_susceptance(x)[opf.dfacts_pos])
        assert opf.compiled.solve().status == cp.OPTIMAL
