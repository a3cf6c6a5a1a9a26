"""gridopt: the grid core of the BR-FedMAPPO toolkit.

Case data (MATPOWER files, bundled IEEE 30 and 118), network matrices, AC/DC power flow, the
measurement model for state estimation, and cvxpy OPFs (DC and SOCP) with moving-target-defence
set-points as parameters, each dispatch checked by an AC power flow. ``gridopt`` imports neither
``detection`` nor ``fedrl``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from gridopt.errors import (
    CaseDataError,
    CaseFormatError,
    GridoptError,
    NetworkError,
    OPFError,
    OPFInfeasibleError,
    OPFSolverError,
)

# the public names and the module each comes from: imported on first use, so that
# ``import gridopt`` (or ``from gridopt import run_ac_pf``) does not load cvxpy for a power flow
_LAZY = {
    "BUNDLED": "gridopt.cases", "Case": "gridopt.cases", "load_case": "gridopt.cases",
    "read_matpower": "gridopt.cases", "write_matpower": "gridopt.cases",
    "BESUnit": "gridopt.devices", "DFactsLine": "gridopt.devices",
    "ACMeasurementModel": "gridopt.measurement", "DCMeasurementModel": "gridopt.measurement",
    "MeasurementSet": "gridopt.measurement", "Network": "gridopt.network",
    "DCOPF": "gridopt.opf", "SOCPOPF": "gridopt.opf", "OPFResult": "gridopt.opf",
    "ACPowerFlow": "gridopt.powerflow", "PowerFlowResult": "gridopt.powerflow",
    "run_ac_pf": "gridopt.powerflow", "run_dc_pf": "gridopt.powerflow",
}

_SUBMODULES = ("cases", "cluster", "devices", "errors", "fastlu", "fastnewton", "idx",
               "measurement", "microgrid", "mtd", "network", "opf", "powerflow", "sparse_util")

if TYPE_CHECKING:
    from gridopt.cases import BUNDLED, Case, load_case, read_matpower, write_matpower
    from gridopt.devices import BESUnit, DFactsLine
    from gridopt.measurement import ACMeasurementModel, DCMeasurementModel, MeasurementSet
    from gridopt.network import Network
    from gridopt.opf import DCOPF, SOCPOPF, OPFResult
    from gridopt.powerflow import ACPowerFlow, PowerFlowResult, run_ac_pf, run_dc_pf


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        if name in _SUBMODULES:                 # ``import gridopt; gridopt.opf.DCOPF``
            return importlib.import_module(f"gridopt.{name}")
        raise AttributeError(f"module 'gridopt' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"

__all__ = ["ACMeasurementModel", "ACPowerFlow", "BESUnit", "BUNDLED", "Case", "CaseDataError",
           "CaseFormatError", "DCMeasurementModel", "DCOPF", "DFactsLine", "GridoptError",
           "MeasurementSet", "Network", "NetworkError", "OPFError", "OPFInfeasibleError",
           "OPFResult", "OPFSolverError", "PowerFlowResult", "SOCPOPF", "load_case",
           "read_matpower", "run_ac_pf", "run_dc_pf", "write_matpower"]
