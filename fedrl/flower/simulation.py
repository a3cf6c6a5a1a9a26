"""``brfed train --engine flower``: the run on Flower's simulation engine, one machine.

:func:`train_flower` starts ``flwr.simulation.run_simulation`` with one virtual SuperNode per
MG (the ClientApp of :mod:`fedrl.flower.client`) and the ServerApp of
:mod:`fedrl.flower.server`, and writes the run folder of the in-process engine: the metrics
rows (the server's aggregation merged with each MG's own records, which on one machine the
server can read), a checkpoint per round and ``final/model.pt`` assembled from the MGs' own
deployed models.
"""

from __future__ import annotations

import io
import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from fedrl.train.config import TrainConfig
from fedrl.train.runfolder import RunFolder


def train_flower(cfg: TrainConfig, run: RunFolder | None, *, calibration: dict | None = None,
                 state_root: str | Path | None = None,
                 on_round: Callable[[dict], None] | None = None, tap=None,
                 mods: Sequence = (), num_cpus: int | None = None,
                 round_timeout: float = 3600.0, min_clients: int | None = None,
                 resume: bool = False, rounds: int | None = None
                 ) -> tuple[list[dict], np.ndarray]:
    """Train ``cfg`` on Flower's simulation engine. ``state_root`` holds the MGs' own folders
    (default ``<run>/clients``); ``mods`` are Flower client mods around every ClientApp
    (fault drills); ``tap`` sees every upload as the server received it; a round completes
    when at least ``min_clients`` MGs upload (default: all). ``resume`` continues the run of
    ``run`` from its last checkpoint; ``rounds`` stops after that many more rounds (no final
    model yet). Returns this call's metrics rows and the server's encoder."""
    os.environ.setdefault("FLWR_TELEMETRY_ENABLED", "0")
    from flwr.simulation import run_simulation

    from fedrl.flower.client import make_client_app
    from fedrl.flower.server import BrFedStrategy, make_server_app

    if state_root is None:
        if run is None:
            raise ValueError("a run without a folder needs a state_root for the MGs' states")
        state_root = run.root / "clients"
    state_root = Path(state_root)
    state = None
    if resume:
        latest = None if run is None else run.latest_checkpoint()
        if latest is None:
            raise ValueError("nothing to resume: the run folder has no checkpoint")
        state = latest[1]
    strategy = BrFedStrategy(cfg, run, client_records=state_root, tap=tap, on_round=on_round,
                             round_timeout=round_timeout, min_clients=min_clients,
                             resume=state, rounds=rounds)
    todo = cfg.rounds - strategy.done if rounds is None else \
        min(rounds, cfg.rounds - strategy.done)
    client_app = make_client_app(state_root, calibration, mods)
    cpus = num_cpus or max(1, os.cpu_count() or 1)
    with warnings.catch_warnings():
        # Ray's start-up tip about a future default for GPU visibility (the run asks for no GPU
        # and keeps today's behaviour, GPUs hidden from the workers): not a problem of the run
        warnings.filterwarnings("ignore", message="Tip: In future versions of Ray",
                                category=FutureWarning)
        run_simulation(make_server_app(strategy), client_app,
                       num_supernodes=len(cfg.client_names()),
                       backend_config={"client_resources": {"num_cpus": cpus, "num_gpus": 0.0},
                                       "init_args": {"num_cpus": cpus, "num_gpus": 0,
                                                     "include_dashboard": False}})
    if len(strategy.rows) != todo or strategy.server is None:
        raise RuntimeError(f"the Flower run stopped after {len(strategy.rows)} of the "
                           f"{todo} rounds asked for (see Flower's log above)")
    phi = strategy.server.global_vec.copy()
    if run is not None and strategy.done + todo == cfg.rounds:
        run.save_final(assemble_final(state_root, strategy.run_uid, cfg.client_names()))
    return strategy.rows, phi


def assemble_final(state_root: Path, run_uid: str, names: Sequence[str]) -> dict:
    """``final/model.pt`` of the in-process engine from the MGs' own deployed models."""
    import torch
    parts = []
    for mg in names:
        data = (Path(state_root) / mg / run_uid / "final.pt").read_bytes()
        parts.append(torch.load(io.BytesIO(data), map_location="cpu", weights_only=False))
    out = dict(parts[0])
    out["agents"] = [a for p in parts for a in p["agents"]]
    for k in ("dfacts_slices", "models", "obs_rms"):
        out[k] = [x for p in parts for x in p[k]]
    out["bounds"] = {a: b for p in parts for a, b in p["bounds"].items()}
    return out
