"""Fault drills: Flower client mods that make a named MG misbehave on the wire.

A mod wraps the ClientApp (``make_client_app(mods=[...])``) the way a faulty or hostile node
would: it runs the honest MG and then spoils its ``train`` reply, so that the server's side --
rejection, counting, the round completing with the others -- is exercised over Flower's real
message path rather than on hand-built uploads.

On a real deployment the drills are named per SuperNode: the App bundle's ``clientapp`` set
to :data:`drill_client` (``fedrl.flower.faults:drill_client``) runs the honest ClientApp
with :class:`NodeDrill`, which reads ``drill`` (one of :data:`FAULTS` or ``"slow"``) and
``drill-delay`` (seconds, for ``"slow"``) from the node configuration.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
from flwr.app import Array, ArrayRecord, Context, Message, RecordDict

from fedrl.flower import protocol
from fedrl.flower.client import make_client_app, node_mg

FAULTS = ("nan", "shape", "raise")


class UploadFault:
    """Spoil the ``train`` replies of some MGs: ``faults[mg]`` is ``"nan"`` (an update of NaN),
    ``"shape"`` (an update one entry short) or ``"raise"`` (the ClientApp fails: Flower sends
    the server an error reply)."""

    def __init__(self, faults: Mapping[str, str]) -> None:
        bad = {k: v for k, v in faults.items() if v not in FAULTS}
        if bad:
            raise ValueError(f"unknown faults {bad}: use one of {FAULTS}")
        self.faults = dict(faults)

    def __call__(self, msg: Message, context: Context,
                 call_next: Callable[[Message, Context], Message]) -> Message:
        fault = self.faults.get(node_mg(context)) if msg.metadata.message_type == \
            protocol.TRAIN else None
        if fault == "raise":
            raise RuntimeError("fault drill: this MG fails its round")
        reply = call_next(msg, context)
        if fault is None or reply.has_error():
            return reply
        update = reply.content.array_records[protocol.UPDATE][protocol.ENCODER].numpy()
        spoiled = np.full_like(update, np.nan) if fault == "nan" else update[:-1].copy()
        content = RecordDict({
            protocol.UPDATE: ArrayRecord({protocol.ENCODER: Array(spoiled)}),
            protocol.REPORT: reply.content.metric_records[protocol.REPORT]})
        return Message(content, reply_to=msg)


class SlowTrain:
    """Delay the ``train`` replies of some MGs: ``delays[mg]`` seconds before the honest
    round (a node past the round's timeout: the server has moved on when it answers)."""

    def __init__(self, delays: Mapping[str, float]) -> None:
        self.delays = {k: float(v) for k, v in delays.items()}

    def __call__(self, msg: Message, context: Context,
                 call_next: Callable[[Message, Context], Message]) -> Message:
        if msg.metadata.message_type == protocol.TRAIN:
            time.sleep(self.delays.get(node_mg(context), 0.0))
        return call_next(msg, context)


class NodeDrill:
    """The fault drill a SuperNode's node configuration names: ``drill = "slow"`` (with
    ``drill-delay`` seconds) or one of :data:`FAULTS`; a node naming none is honest."""

    def __call__(self, msg: Message, context: Context,
                 call_next: Callable[[Message, Context], Message]) -> Message:
        drill = str(context.node_config.get("drill", ""))
        if not drill:
            return call_next(msg, context)
        mg = node_mg(context)
        if drill == "slow":
            delay = float(context.node_config.get("drill-delay", 3600.0))
            return SlowTrain({mg: delay})(msg, context, call_next)
        return UploadFault({mg: drill})(msg, context, call_next)


drill_client = make_client_app(Path("flower-state"), mods=[NodeDrill()])
"""The ClientApp with the drills of the node configuration (for ``clientapp`` in a bundle)."""
