"""The components a Flower App bundle names for a real deployment (``flwr run``).

``deploy/flower/pyproject.toml`` is that bundle: ``serverapp = "fedrl.flower.app:server"``,
``clientapp = "fedrl.flower.app:client"``. Both read their settings from Flower's
configurations, so one installed package serves every node:

* the run configuration (``[tool.flwr.app.config]``, or ``flwr run -c``): ``out`` (the run
  folder the server writes, required), ``train-config`` (a TOML or JSON TrainConfig file; ""
  the defaults), ``rounds`` (0: the configuration's), ``min-clients`` (0: every MG),
  ``round-timeout`` (seconds), ``client-records`` (a folder where the server can read the MGs'
  own records, for full metrics rows on one machine; "" none), ``resume`` (true: continue
  the run in ``out`` after its last checkpoint -- the server's machine died or was stopped;
  the SuperNodes answer the round it asks for from their own saved states);
* each SuperNode's node configuration (``--node-config``): ``mg`` (which microgrid the node
  is), ``state-dir`` (its own folder) and optionally ``calibration`` (a calibration.json to use
  instead of calibrating once on the node).
"""

from __future__ import annotations

from logging import INFO
from pathlib import Path

from flwr.app import Context
from flwr.serverapp import Grid, ServerApp
from flwr.supercore import log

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
    if bool(run_config.get("resume", False)):
        latest = run.latest_checkpoint()
        if latest is None:
            raise ValueError(f"resume: {run.root} holds no checkpoint to continue from")
        options["resume"] = latest[1]
    return cfg, run, options


server = ServerApp()


@server.main()
def main(grid: Grid, context: Context) -> None:
    """Start the run folder and run the federation over the connected SuperNodes."""
    cfg, run, options = run_settings(dict(context.run_config))
    if "resume" in options:                 # the run's own config.json, its resumes added
        done = int(options["resume"]["rounds_done"])
        old = run.read_config()
        extra = {k: v for k, v in old.items() if k not in ("train", "versions", "git_commit")}
        extra["resumes"] = [*old.get("resumes", []), {"rounds_done": done,
                                                      "run_config": dict(context.run_config)}]
        run.write_config(old["train"], extra)
        log(INFO, "BR-FedMAPPO: resuming run %s after round %d",
            options["resume"]["run_uid"], done)
    else:
        run.check_fresh()
        run.write_config(cfg.to_dict(), {"engine": "flower",
                                         "run_config": dict(context.run_config)})
    BrFedStrategy(cfg, run, **options).execute(grid)


client = make_client_app(Path("flower-state"))
