"""The Flower ``ClientApp`` of BR-FedMAPPO: one microgrid.

A node is one MG: its name comes from the node configuration (``mg = "mg_2"``), or, in
simulation, from its partition id (``partition-id`` 1 is ``mg_2``). What it learns stays in its
own state folder (``state-dir`` in the node configuration, else ``<state root>/<mg>``):
``<run>/states/NNNN.pt`` (its models with the private heads, optimiser, observation and
return normalisers, reward history after NNNN rounds; written after every round, so that the
node's ClientApp may run in any process, the last 3 kept for a server that resumes),
``<run>/rounds/NNNN.json`` (its own detection metrics and PPO statistics of every round) and
``<run>/final.pt`` (its deployed model).

Every round it loads the server's encoder, steps its own copy of the environment, built for
its MG only (:class:`fedrl.train.loop.Trainer` with ``agents=(mg,)``), against the tie schedule
the server published for the round (scheduled ties), runs PPO, and replies with the upload of
:func:`fedrl.flower.protocol.upload`: the flat encoder update and ``(R_i, eta_q,i, n_i)``.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Sequence
from pathlib import Path

from flwr.app import Context, Message, RecordDict
from flwr.clientapp import ClientApp

from fedrl.flower import protocol
from fedrl.train.config import TrainConfig
from fedrl.train.runfolder import atomic_write_bytes, atomic_write_text

# the trainers this process holds, by (run, MG, state folder), with the round they are at
_TRAINERS: dict[tuple[str, str, str], object] = {}


def node_mg(context: Context) -> str:
    """The MG a node is: ``mg`` of its node configuration, else its simulation partition."""
    cfg = context.node_config
    if "mg" in cfg:
        return str(cfg["mg"])
    if "partition-id" in cfg:
        return f"mg_{int(cfg['partition-id']) + 1}"
    raise protocol.ProtocolError("the node configuration names no microgrid: start the "
                                 "SuperNode with --node-config \"mg='mg_1'\"")


class MicrogridNode:
    """One MG's state on its own disk, and the trainer built from it."""

    def __init__(self, mg: str, state_dir: Path, calibration: dict | None) -> None:
        self.mg = mg
        self.state_dir = Path(state_dir)
        self.calibration = calibration

    def _calibration(self, cfg: TrainConfig) -> dict | None:
        """The detector calibration: the one given, else the node's cached one (None: the
        trainer calibrates, and the result is cached)."""
        if self.calibration is not None:
            return self.calibration
        path = self.state_dir / "calibration.json"
        return json.loads(path.read_text()) if path.exists() else None

    def _states(self, run_uid: str) -> dict[int, Path]:
        """The MG's saved states of a run by the rounds they hold."""
        folder = self.state_dir / run_uid / "states"
        return {int(p.stem): p for p in folder.glob("*.pt")} if folder.is_dir() else {}

    def trainer(self, run_uid: str, cfg: TrainConfig, r: int | None):
        """The trainer of this MG at the start of round ``r``: the state it saved after round
        ``r - 1`` (from disk unless this process holds it); if it missed rounds, its latest
        state before ``r`` (it rejoins with it); ``r=None``: its latest state. A server that
        resumes from an earlier round gets the MG's state of that round."""
        import torch

        from fedrl.train.loop import Trainer
        key = (run_uid, self.mg, str(self.state_dir))
        tr = _TRAINERS.get(key)
        states = self._states(run_uid)
        want = max(states, default=0) if r is None else \
            max((k for k in states if k <= r), default=0)
        if tr is not None and tr.rounds_done == want:
            if r is not None:
                tr.rounds_done = r
            return tr
        if tr is not None:
            tr.close()
        local = dataclasses.replace(cfg, envs=1)        # speed only: the same numbers
        tr = Trainer(local, None, calibration=self._calibration(cfg), agents=(self.mg,))
        cal = self.state_dir / "calibration.json"
        if self.calibration is None and not cal.exists():
            self.state_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(cal, json.dumps(tr.calibration))
        if want in states:
            tr.load_state_dict(torch.load(states[want], map_location="cpu",
                                          weights_only=False))
        if r is not None:
            tr.rounds_done = r                  # (unchanged unless it missed rounds)
        _TRAINERS[key] = tr
        return tr

    def save(self, run_uid: str, tr, r: int, local, keep: int = 3) -> None:
        """The MG's state after round ``r`` (the last ``keep`` kept) and its own record of
        the round."""
        import torch
        folder = self.state_dir / run_uid
        (folder / "rounds").mkdir(parents=True, exist_ok=True)
        (folder / "states").mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        torch.save(tr.state_dict(), buf)
        atomic_write_bytes(folder / "states" / f"{r + 1:04d}.pt", buf.getvalue())
        for old in sorted(self._states(run_uid))[:-keep]:
            (folder / "states" / f"{old:04d}.pt").unlink(missing_ok=True)
        record = {"round": r, "per": local.per[self.mg], "ppo": local.ppo.get(self.mg, {}),
                  "env_s": local.env_s, "learn_s": local.learn_s}
        atomic_write_text(folder / "rounds" / f"{r:04d}.json", json.dumps(record))

    def save_final(self, run_uid: str, tr, global_vec) -> None:
        import torch
        buf = io.BytesIO()
        torch.save(tr.final_state(global_vec), buf)
        atomic_write_bytes(self.state_dir / run_uid / "final.pt", buf.getvalue())


def make_client_app(state_root: str | Path = "flower-state", calibration: dict | None = None,
                    mods: Sequence = ()) -> ClientApp:
    """The ClientApp of one MG. ``state_root`` holds the nodes' folders when the node
    configuration names none; ``calibration`` is the cluster's detector calibration (None:
    each node calibrates once and keeps it in its folder); ``mods`` are Flower client mods
    around every call (fault drills: :mod:`fedrl.flower.faults`)."""
    app = ClientApp(mods=list(mods))

    def node(context: Context) -> MicrogridNode:
        mg = node_mg(context)
        folder = context.node_config.get("state-dir")
        cal = calibration
        if cal is None and context.node_config.get("calibration"):
            cal = _read_calibration(str(context.node_config["calibration"]))
        return MicrogridNode(mg, Path(str(folder)) if folder else Path(state_root) / mg, cal)

    @app.query("hello")
    def hello(msg: Message, context: Context) -> Message:
        run_uid, cfg, _ = protocol.read_config(msg.content)
        n = node(context)
        tr = n.trainer(run_uid, cfg, None)
        return Message(protocol.identity(n.mg, tr.obs_dim), reply_to=msg)

    @app.train()
    def train(msg: Message, context: Context) -> Message:
        run_uid, cfg, _ = protocol.read_config(msg.content)
        r, phi, schedule = protocol.read_broadcast(msg.content)
        n = node(context)
        tr = n.trainer(run_uid, cfg, r)
        local = tr.local_round(r, phi, schedule)
        tr.rounds_done = r + 1
        n.save(run_uid, tr, r, local)
        (up,) = local.uploads
        return Message(protocol.upload(up.update, up.report), reply_to=msg)

    @app.query("final")
    def final(msg: Message, context: Context) -> Message:
        run_uid, cfg, _ = protocol.read_config(msg.content)
        _, phi = protocol.read_final(msg.content)
        n = node(context)           # an MG absent from the last rounds deploys what it has
        n.save_final(run_uid, n.trainer(run_uid, cfg, None), phi)
        return Message(RecordDict(), reply_to=msg)

    return app


_CALIBRATIONS: dict[str, dict] = {}


def _read_calibration(path: str) -> dict:
    """A calibration.json named by the node configuration (read once per process)."""
    if path not in _CALIBRATIONS:
        _CALIBRATIONS[path] = json.loads(Path(path).read_text())
    return _CALIBRATIONS[path]

