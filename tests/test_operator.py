"""The operator's belief and its bill (fedrl.env.operator), checked by hand on the 30-bus MG."""

from __future__ import annotations

import numpy as np
import pytest

from fedrl.env.operator import Operator, Reference
from gridopt import DCOPF
from gridopt.microgrid import preset
from gridopt.opf.accheck import ac_check


@pytest.fixture(scope="module")
def mg():
    m = preset("ieee30", seed=1).microgrids[0]
    opf = DCOPF(m.network, dfacts=m.dfacts, bes=m.bes, boundary_bus=m.boundary_bus,
                solver="CLARABEL")
    op = Operator(opf, m.forecast, imbalance_price_ratio=3.0)
    op.set_references([Reference(100.0, 1.0, 50.0, 4.0), Reference(100.0, 1.0, 50.0, 6.0)])
    return m, opf, op


def test_prices_come_from_the_references(mg):
    _, _, op = mg
    assert op.energy_price == pytest.approx(5.0) and op.price == pytest.approx(15.0)


def test_belief_is_the_estimate_rolled_by_the_forecast_or_the_forecast(mg):
    m, _, op = mg
    k = 10
    f_now, f_next = m.forecast(k)[0], m.forecast(k + 1)[0]
    buses = op.est_bus
    est = (buses, 1.1 * m.loads(k)[0][buses])
    b = op.next_belief(k + 1, est)
    ratio = f_next[buses] / f_now[buses]
    assert b[buses] == pytest.approx(1.1 * m.loads(k)[0][buses] * ratio)
    others = np.setdiff1d(np.arange(m.case.n_bus), buses)
    assert b[others] == pytest.approx(f_next[others])
    assert np.array_equal(op.next_belief(k + 1, None), f_next)        # after a flag
    # negative estimates (noise, attacks) are not loads
    assert op.next_belief(k + 1, (buses, -np.ones(buses.size)))[buses].max() == 0.0
    # the slack bus and the boundary bus are never estimated
    assert not set(m.case.bus_index([1, 22]).tolist()) & set(buses.tolist())


def test_islanded_supply_sheds_proportionally_and_shares_the_mismatch(mg):
    m, opf, op = mg
    pd, qd = m.loads(36)                                  # the evening peak
    res = opf.solve(pd_mw=0.8 * pd, qd_mvar=0.8 * qd, islanded=True, ac_check=False)
    served, served_q, shed, pg = op.island_supply(res, pd, qd)
    supply = op.pmax[op.local].sum() + res.bes.p_mw.sum()
    frac = min(1.0, supply / pd.sum())
    assert frac < 1.0                                     # the local supply falls short
    assert served == pytest.approx(pd * frac) and served_q == pytest.approx(qd * frac)
    assert shed.sum() == pytest.approx(pd.sum() * (1 - frac))
    local = op.gen_rows[op.local]
    assert pg[local].sum() + res.bes.p_mw.sum() == pytest.approx(served.sum())
    assert np.all(pg[local] <= op.pmax[op.local] + 1e-9)
    up = op.gen_rows[op.upstream]
    assert np.all(pg[up] == 0.0)
    # the mismatch is shared by headroom
    room = op.pmax[op.local] - res.pg[local]
    gain = pg[local] - res.pg[local]
    assert gain / gain.sum() == pytest.approx(room / room.sum())


def test_connected_bill_settles_the_deviation_at_the_imbalance_price(mg):
    m, opf, op = mg
    pd, qd = m.loads(20)
    believed = 1.1 * pd                                   # the operator over-schedules
    res = opf.solve(pd_mw=believed, qd_mvar=1.1 * qd, ac_check=False)
    ac = ac_check(opf, res, pd_mw=pd, qd_mvar=qd)
    assert ac.converged
    bill = op.settle(res, ac, islanded=False)
    assert bill.imbalance_mw == pytest.approx(pd.sum() - believed.sum(), abs=1e-5)
    assert bill.imbalance_cost == pytest.approx(op.price * abs(bill.imbalance_mw))
    pg = res.pg[op.gen_rows].copy()
    pg[op.slack] += ac.losses_mw
    assert bill.cost == pytest.approx(opf.costs.value(pg) + bill.imbalance_cost, rel=1e-9)
    # with perfect information there is nothing to settle
    exact = opf.solve(pd_mw=pd, qd_mvar=qd, ac_check=False)
    ref = op.settle(exact, ac_check(opf, exact), islanded=False)
    assert abs(ref.imbalance_mw) < 1e-5
    # islanded: no settlement, lost sales for the shed load
    isl = op.settle(res, None, islanded=True, shed_mw=2.0)
    assert isl.imbalance_mw == 0.0
    pg = res.pg[op.gen_rows].copy()
    assert isl.cost == pytest.approx(opf.costs.value(pg) - opf.costs.c0[op.upstream].sum()
                                     + 2.0 * op.energy_price)
