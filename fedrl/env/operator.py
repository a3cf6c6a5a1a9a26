"""The microgrid operator's side of a step: what it believes, and what the physics then bills.

An operator dispatches on what it *believes*: the loads of step ``k`` come from its state
estimate of step ``k - 1`` rolled forward with the forecast's shape, or from the day-ahead
forecast when the detector flagged that estimate (the trusted fallback: the forecast is worse
than a clean estimate — the true loads drift from it by an AR(1) error — but an attacker
cannot touch it); the tie exchange comes from the schedule received over the tie channel.
The physics then runs on the true loads (:func:`island_supply` applies the paper's
proportional shedding ``L <- L min(1, S / D)`` when an islanded microgrid's local supply falls
short, and shares the real-time mismatch among the local generators), and
:meth:`Operator.settle` bills the outcome:

* connected, the grid connection (the slack) covers whatever the belief got wrong; its energy
  is paid at the schedule plus the losses, and the deviation from the schedule at the
  real-time imbalance price ``pi`` (``imbalance_price_ratio`` x the MG's mean marginal import
  price, a two-price settlement simplified to one symmetric price);
* islanded, there is no settlement: the local generators' actual outputs are paid at their own
  cost curves;
* load shed (islanded) is energy not sold: its revenue is lost at the mean import price, so
  that shedding never looks like a saving of generation cost (the customers' loss is the
  reward's separate shedding term).

The no-MTD reference of ``Delta C`` is the same bill for the dispatch with perfect information
(true loads), no D-FACTS, BES or tie action, connected: it depends on the MG and the step only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gridopt import idx
from gridopt.opf.result import ACCheck, OPFResult


@dataclass
class Reference:
    """The no-MTD, perfect-information bill of one step (cached per MG and step)."""

    cost: float               # $/h
    losses_mw: float
    import_mw: float          # scheduled import plus losses
    marginal_price: float     # $/MWh of the import at that point


@dataclass
class Bill:
    """What one step costs the operator."""

    cost: float               # $/h: generation (actual outputs), BES wear, imbalance, lost sales
    imbalance_mw: float       # metered import minus schedule, net of losses (0 islanded)
    imbalance_cost: float     # $/h
    pg_actual: np.ndarray     # MW per in-service generator, as billed


class Operator:
    """Belief and billing rules of one microgrid (static data computed once)."""

    def __init__(self, opf, forecast, *, imbalance_price_ratio: float) -> None:
        self.opf = opf
        self.net = opf.net
        self.forecast = forecast                 # callable k -> (pd, qd) MW / MVAr
        net, case = self.net, self.net.case
        pd0 = case.bus[:, idx.PD]
        qd0 = case.bus[:, idx.QD]
        with np.errstate(divide="ignore", invalid="ignore"):
            self.q_ratio = np.where(pd0 > 0, qd0 / pd0, 0.0)      # constant power factor
        self.gen_rows = net.gen_rows
        self.upstream = opf.upstream                       # in-service positions
        self.local = opf.local_gens
        ref_bus = net.bus_types.ref
        slack = np.flatnonzero(np.isin(net.gen_bus, ref_bus))
        self.slack = int(slack[0]) if slack.size else None
        gen = case.gen[net.gen_rows]
        self.pmax, self.pmin = gen[:, idx.PMAX], gen[:, idx.PMIN]
        # the buses whose load the operator takes from its state estimate: loaded buses that
        # carry no balancing generator (the grid connection, or the islanded slack) and are
        # not the boundary bus (its meter mixes the load with the tie exchange)
        skip = set(ref_bus.tolist()) | set(net.gen_bus[self.upstream].tolist())
        if opf.boundary_index is not None:
            skip.add(int(opf.boundary_index))
        self.est_bus = np.array([b for b in np.flatnonzero(pd0 > 0) if b not in skip],
                                dtype=np.int64)
        isl = opf.island_slack
        self.island_slack_bus = int(net.gen_bus[isl]) if isl is not None else -1
        self.est_bus_islanded = self.est_bus[self.est_bus != self.island_slack_bus]
        self.ratio = imbalance_price_ratio
        self.price = 0.0                 # the imbalance price, $/MWh (set by set_references)
        self.energy_price = 0.0          # the mean marginal import price, $/MWh
        self.references: list[Reference] = []

    # ------------------------------------------------------------------ references
    def set_references(self, refs: list[Reference]) -> None:
        self.references = refs
        prices = [r.marginal_price for r in refs if np.isfinite(r.marginal_price)]
        self.energy_price = float(np.mean(prices)) if prices else 0.0
        self.price = self.ratio * self.energy_price

    def marginal_import_price(self, import_mw: float) -> float:
        """$/MWh of the grid connection at an import of ``import_mw``."""
        c = self.opf.costs
        if self.slack is None:
            return float("nan")
        k = self.slack
        if k in c.pwl_gens:
            j = c.pwl_gens.index(k)
            vals = c.pwl_slopes[j] * import_mw + c.pwl_intercepts[j]
            return float(c.pwl_slopes[j][int(np.argmax(vals))])
        return float(2 * c.c2[k] * import_mw + c.c1[k])

    # ------------------------------------------------------------------ belief
    def believed_q(self, pd_mw: np.ndarray) -> np.ndarray:
        return pd_mw * self.q_ratio

    def estimated_loads(self, p_inj_mw: np.ndarray, pg_mw: np.ndarray | None,
                        bes_mw: np.ndarray | None, islanded: bool
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Loads recovered from the estimated injections: ``G_b - p_b`` at the buses the
        operator estimates, ``G_b`` its own generators' outputs (``pg_mw`` per case row) and
        BES outputs there. Returns ``(buses, loads_mw)``."""
        buses = self.est_bus_islanded if islanded else self.est_bus
        at, add = [], []
        if pg_mw is not None:
            at.append(self.net.gen_bus)
            add.append(pg_mw[self.gen_rows])
        if bes_mw is not None and len(self.opf.bes):
            at.append(self.opf.bes_bus)
            add.append(np.asarray(bes_mw, float))
        # one bincount over generators then BES units: the additions np.add.at made, in the
        # same order (so the same sums), without its per-call overhead
        G = np.bincount(np.concatenate(at), np.concatenate(add), self.net.n_bus) if at \
            else np.zeros(self.net.n_bus)
        return buses, G[buses] - p_inj_mw[buses]

    def next_belief(self, k_next: int, estimate: tuple[np.ndarray, np.ndarray] | None
                    ) -> np.ndarray:
        """Loads (MW) the operator dispatches step ``k_next`` on: the forecast, with the
        estimated buses replaced by their estimate rolled forward by the forecast's shape
        (``estimate`` is None after a flagged step: then the forecast alone)."""
        f_next = self.forecast(k_next)[0].copy()
        if estimate is None:
            return f_next
        buses, loads = estimate
        f_now = self.forecast(k_next - 1)[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(f_now[buses] > 0, f_next[buses] / f_now[buses], 1.0)
        f_next[buses] = np.maximum(loads, 0.0) * ratio
        return f_next

    # ------------------------------------------------------------------ physics helpers
    def island_supply(self, res: OPFResult, pd_mw: np.ndarray, qd_mvar: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Islanded real time: proportional shedding ``L min(1, S / D)`` where the local
        supply ``S`` (local generators' capacity plus the BES net output) falls short of the
        demand ``D``, and the mismatch between the served load and the local set-points
        shared among the local generators by their headroom (or footroom), as their
        frequency control would. Returns ``(served_pd, served_qd, shed_mw, pg_mw)``, the
        last per case generator row."""
        bes = float(np.sum(res.bes.p_mw)) if len(self.opf.bes) else 0.0
        demand = float(np.sum(np.maximum(pd_mw, 0.0)))
        supply = float(np.sum(self.pmax[self.local])) + bes
        frac = min(1.0, supply / demand) if demand > 0 else 1.0
        frac = max(frac, 0.0)
        scale = np.where(pd_mw > 0, frac, 1.0)
        served, served_q = pd_mw * scale, qd_mvar * scale
        shed = pd_mw - served
        pg = res.pg.copy()
        pos = self.gen_rows[self.local]
        set_pts = pg[pos]
        gap = float(np.sum(served)) - float(np.sum(set_pts)) - bes
        room = (self.pmax[self.local] - set_pts) if gap > 0 else (set_pts - self.pmin[self.local])
        room = np.maximum(room, 0.0)
        if room.sum() > 0:
            pg[pos] = set_pts + np.sign(gap) * np.minimum(abs(gap), room.sum()) * room / room.sum()
        if self.upstream.size:
            pg[self.gen_rows[self.upstream]] = 0.0
        return served, served_q, shed, pg

    # ------------------------------------------------------------------ billing
    def settle(self, res: OPFResult, ac: ACCheck | None, *, islanded: bool,
               pg_mw: np.ndarray | None = None, imbalance_guess_mw: float = 0.0,
               losses_guess_mw: float = 0.0, shed_mw: float = 0.0) -> Bill:
        """Bill a step (see the module docstring). ``pg_mw`` (per case row) are the outputs
        the real-time control set (islanded), default the OPF's set-points; without a
        converged AC check the imbalance and losses are the guesses passed in."""
        opf = self.opf
        pg = (res.pg if pg_mw is None else pg_mw)[self.gen_rows].copy()
        ok = ac is not None and ac.converged
        losses = float(ac.losses_mw) if ok else float(losses_guess_mw)
        wear = float(sum(u.degradation_cost * (c + d) for u, c, d in
                         zip(opf.bes, res.bes.charge_mw, res.bes.discharge_mw)))
        imbalance = imb_cost = 0.0
        if islanded:
            if ok and opf.island_slack is not None and np.isfinite(ac.slack_pg_mw):
                pg[opf.island_slack] = float(ac.slack_pg_mw)     # it covered the losses
            cost = opf.costs.value(pg)
            if self.upstream.size:
                cost -= float(np.sum(opf.costs.c0[self.upstream]))
        else:
            if self.slack is not None:
                shift = float(ac.slack_shift_mw) if ok else imbalance_guess_mw + losses
                imbalance = shift - losses
                pg[self.slack] += losses          # the import bought: schedule + losses
                imb_cost = self.price * abs(imbalance)
            cost = opf.costs.value(pg) + imb_cost
        cost += self.energy_price * max(shed_mw, 0.0)
        return Bill(cost=float(cost + wear), imbalance_mw=float(imbalance),
                    imbalance_cost=float(imb_cost), pg_actual=pg)

    def reference(self, res: OPFResult, ac: ACCheck | None) -> Reference:
        """The bill of the perfect-information, no-MTD dispatch ``res`` (checked by ``ac``)."""
        bill = self.settle(res, ac, islanded=False)
        imp = float(bill.pg_actual[self.slack]) if self.slack is not None else 0.0
        losses = float(ac.losses_mw) if ac is not None and ac.converged else float("nan")
        return Reference(cost=bill.cost, losses_mw=losses, import_mw=imp,
                         marginal_price=self.marginal_import_price(imp))
