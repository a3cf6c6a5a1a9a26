"""Fault drills: Flower client mods that make a named MG misbehave on the wire.

A mod wraps the ClientApp (``make_client_app(mods=[...])``) the way a faulty or hostile node
would: it runs the honest MG and then spoils its ``train`` reply, so that the server's side --
rejection, counting, the round completing with the others -- is exercised over Flower's real
message path rather than on hand-built uploads.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from flwr.app import Array, ArrayRecord, Context, Message, RecordDict

from fedrl.flower import protocol
from fedrl.flower.client import node_mg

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
