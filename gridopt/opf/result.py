"""Results of an OPF solve and of the AC power-flow check of its dispatch."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class Violation:
    """One limit violation found by the AC check."""

    kind: str             # "voltage_low", "voltage_high", "overload"
    element: str          # "bus 12" or "branch 7" (MATPOWER bus number, 1-based branch row)
    value: float          # p.u. voltage or loading in percent
    limit: float

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ACCheck:
    """The AC power flow run with the OPF's generator set-points (the slack takes the losses).

    ``converged=False`` is a reported outcome: the other fields then describe the last
    iterate and ``mismatch`` (p.u.) says how far it was from a solution.
    """

    converged: bool
    iterations: int
    mismatch: float
    vm: np.ndarray                 # p.u. per bus
    va_deg: np.ndarray
    vm_min: float
    vm_max: float
    loading_pct: np.ndarray        # per case branch row, NaN where unrated or out of service
    max_loading_pct: float
    losses_mw: float
    slack_bus: int                 # MATPOWER number
    slack_pg_mw: float             # what the slack generator ends up producing
    slack_shift_mw: float          # ... minus what the OPF asked of it
    v_band: tuple[float, float] | None      # the band applied to every bus, None: the case's
    vmin_limit: np.ndarray | None = None    # the limits applied, p.u. per bus (Inf: no limit)
    vmax_limit: np.ndarray | None = None
    violations: list[Violation] = field(default_factory=list)
    v: np.ndarray | None = field(default=None, repr=False)     # complex solution, p.u.

    def describe_voltage_limits(self) -> str:
        """The voltage limits checked, in words: ``V in [0.94, 1.06] p.u.`` for a band, else
        the case's per-bus ``VMIN``/``VMAX`` and their range."""
        if self.v_band is not None:
            return f"V in [{self.v_band[0]:g}, {self.v_band[1]:g}] p.u."
        if self.vmin_limit is None or self.vmin_limit.size == 0:
            return "the case's VMIN/VMAX"
        lo = np.unique(self.vmin_limit)
        hi = np.unique(self.vmax_limit)

        def span(v: np.ndarray) -> str:
            return f"{v[0]:g}" if v.size == 1 else f"{v[0]:g}-{v[-1]:g}"
        if lo.size == 1 and hi.size == 1:
            return f"V in [{span(lo)}, {span(hi)}] p.u. (the case's VMIN/VMAX)"
        return f"the case's per-bus VMIN/VMAX (VMIN {span(lo)}, VMAX {span(hi)} p.u.)"

    def to_dict(self, *, arrays: bool = True) -> dict:
        out = {
            "converged": bool(self.converged), "iterations": int(self.iterations),
            "mismatch": float(self.mismatch), "vm_min": float(self.vm_min),
            "vm_max": float(self.vm_max), "max_loading_pct": _num(self.max_loading_pct),
            "losses_mw": float(self.losses_mw), "slack_bus": int(self.slack_bus),
            "slack_pg_mw": float(self.slack_pg_mw), "slack_shift_mw": float(self.slack_shift_mw),
            "v_band": list(self.v_band) if self.v_band is not None else None,
            "v_limits": "band" if self.v_band is not None else "case",
            "violations": [v.to_dict() for v in self.violations],
        }
        if arrays:
            out["vm"] = [float(v) for v in self.vm]
            out["va_deg"] = [float(v) for v in self.va_deg]
            out["loading_pct"] = [_num(v) for v in self.loading_pct]
            if self.vmin_limit is not None:
                out["vmin_limit"] = [_num(v) for v in self.vmin_limit]
                out["vmax_limit"] = [_num(v) for v in self.vmax_limit]
        return out


@dataclass
class BESDispatch:
    """Per BES unit (in the OPF's device order): what was asked and what the OPF did, MW/MWh."""

    bus: np.ndarray
    setpoint_mw: np.ndarray        # asked net discharge (+) / charge (-)
    p_mw: np.ndarray               # dispatched net discharge
    deviation_mw: np.ndarray       # p_mw - setpoint_mw (non-zero only where infeasible)
    charge_mw: np.ndarray
    discharge_mw: np.ndarray
    soc_mwh: np.ndarray            # at the start of the step
    soc_next_mwh: np.ndarray       # after the step, per eq:bes

    def to_dict(self) -> dict:
        return {k: [float(x) for x in np.atleast_1d(v)] for k, v in asdict(self).items()}


@dataclass
class OPFResult:
    """One OPF solve in MATPOWER units ($/h, MW, MVAr, p.u., degrees).

    ``objective`` is the operating cost (generation per the case's ``gencost`` plus BES
    wear); ``penalty`` prices what the soft constraints gave up (load shed at VOLL, line
    overloads, BES set-point moves), so ``total_cost = objective + penalty`` is what the
    solver minimised.
    """

    status: str
    formulation: str
    solver: str
    objective: float
    generation_cost: float
    penalty: float
    pg: np.ndarray                 # MW per case gen row (0 for out-of-service)
    shed_mw: np.ndarray            # per bus
    line_slack_mw: np.ndarray      # per case branch row, flow above rateA the OPF accepted
    flow_mw: np.ndarray            # from-end active flow per case branch row
    bes: BESDispatch
    export_mw: float
    islanded: bool
    solve_time_s: float
    iterations: int
    qg: np.ndarray | None = None   # SOCP only
    vm: np.ndarray | None = None   # SOCP only: sqrt(w)
    va_deg: np.ndarray | None = None
    reactance: np.ndarray | None = None   # in-service branch reactances used (p.u.)
    ac_check: ACCheck | None = None

    @property
    def total_cost(self) -> float:
        return self.objective + self.penalty

    @property
    def shed_total_mw(self) -> float:
        return float(np.sum(self.shed_mw))

    def to_dict(self, *, arrays: bool = True) -> dict:
        out = {
            "status": self.status, "formulation": self.formulation, "solver": self.solver,
            "objective": float(self.objective), "generation_cost": float(self.generation_cost),
            "penalty": float(self.penalty), "total_cost": float(self.total_cost),
            "pg": [float(x) for x in self.pg], "shed_mw": float(self.shed_total_mw),
            "shed_mw_by_bus": [float(x) for x in self.shed_mw],
            "line_slack_mw": float(np.sum(self.line_slack_mw)),
            "export_mw": float(self.export_mw), "islanded": bool(self.islanded),
            "bes": self.bes.to_dict(), "solve_time_s": float(self.solve_time_s),
            "iterations": int(self.iterations),
        }
        if arrays:
            out["flow_mw"] = [float(x) for x in self.flow_mw]
            out["line_slack_mw_by_branch"] = [float(x) for x in self.line_slack_mw]
            if self.qg is not None:
                out["qg"] = [float(x) for x in self.qg]
            if self.vm is not None:
                out["vm"] = [float(x) for x in self.vm]
            if self.va_deg is not None:
                out["va_deg"] = [float(x) for x in self.va_deg]
        out["ac_check"] = self.ac_check.to_dict(arrays=arrays) if self.ac_check else None
        return out


def _num(x: float) -> float | None:
    """JSON has no NaN: unrated quantities become null."""
    return None if x is None or not np.isfinite(x) else float(x)
