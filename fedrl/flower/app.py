"""The components a Flower App bundle names for a real deployment (``flwr run``).

``deploy/flower/pyproject.toml`` is that bundle: ``serverapp = "fedrl.flower.app:server"``,
``clientapp = "fedrl.flower.app:client"``. Both read their settings from Flower's
configurations, so one installed package serves every node:

* the run configuration (``[tool.flwr.app.config]``, or ``flwr run -c``): ``out`` (the run
  folder the server writes, required), ``train-config`` (a TOML or JSON TrainConfig file; ""
  the defaults), ``rounds`` (0: the configuration's), ``min-clients`` (0: every MG),
  ``round-timeout`` (seconds), ``client-records`` (a folder where the server can read the MGs'
  own records, for full metrics rows on one machine; "" none);
* each SuperNode's node configuration (``--node-config``): ``mg`` (which microgrid the node
  is), ``state-dir`` (its own folder) and optionally ``calibration`` (a calibration.json to use
  instead of calibrating once on the node).
"""

from __future__ import annotations

from pathlib import Path

from flwr.app import Context
from flwr.serverapp import Grid, ServerApp

from fedrl.flower.client import make_client_app
from fedrl.flower.server import BrFedStrategy
from fedrl.train.config import TrainConfig
from fedrl.train.runfolder import RunFolder


def run_settings(run_config: dict) -> tuple[TrainConfig, RunFolder, dict]:
    """The training configuration (ties scheduled), the run folder and the strategy's options
    of a run configuration."""
    path = str(run_config.get("train-config", ""))
    cfg = TrainConfig.load(path) if path else TrainConfig()
    if int(run_config.get("rounds", 0)):
        cfg.rounds = int(run_config["rounds"])
    cfg.ties = "scheduled"
    cfg.validate()
    if not str(run_config.get("out", "")):
        raise ValueError("the run configuration needs out = the run folder")
    run = RunFolder(str(run_config["out"]))
    records = str(run_config.get("client-records", ""))
    options = {"min_clients": int(run_config.get("min-clients", 0)) or None,
               "round_timeout": float(run_config.get("round-timeout", 3600.0)),
               "client_records": records or None}
    return cfg, run, options


server = ServerApp()


@server.main()
def main(grid: Grid, context: Context) -> None:
    """Start the run folder and run the federation over the connected SuperNodes."""
    cfg, run, options = run_settings(dict(context.run_config))
    run.check_fresh()
    run.write_config(cfg.to_dict(), {"engine": "flower", "run_config": dict(context.run_config)})
    BrFedStrategy(cfg, run, **options).execute(grid)


client = make_client_app(Path("flower-state"))
