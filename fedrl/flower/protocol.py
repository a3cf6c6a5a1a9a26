"""What the Flower messages of BR-FedMAPPO hold, read and written in one place.

Server to a microgrid (nothing private in it):

* ``query.hello`` -- ``config``: the run's id and its training configuration (JSON). The reply
  names the microgrid and its encoder's input size (``identity``: ``mg``, ``obs_dim``): the
  server learns which node is which MG, and checks that every MG builds the same encoder.
* ``train`` -- ``global``: the encoder ``Phi^r`` (one flat float32 array), ``schedule``: the tie
  schedule published for the round, ``config``: the run id, the round and the configuration.
  The reply is the upload, and nothing else leaves the client: ``update`` holds one flat
  float32 array, the encoder update ``Delta Phi_i`` (the same size in every MG whatever its
  devices), ``report`` the three scalars ``reward`` (``R_i``), ``quality`` (``eta_q,i``) and
  ``n_samples`` (``n_i``).
* ``query.final`` -- ``global``: the final encoder ``Phi^R``; each MG writes its deployed model
  on its own disk and replies with an empty acknowledgement.

Reading an upload never raises: a missing or malformed part becomes ``None`` (no update) or a
NaN claim, which the aggregation rule then rejects and names (``rejected``) while the round
goes on with the others.
"""

from __future__ import annotations

import json
import math

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, MessageType, MetricRecord, RecordDict

from fedrl.federation.aggregation import ClientReport
from fedrl.train.config import TrainConfig

TRAIN = MessageType.TRAIN
HELLO = f"{MessageType.QUERY}.hello"
FINAL = f"{MessageType.QUERY}.final"

GLOBAL, SCHEDULE, CONFIG = "global", "schedule", "config"
UPDATE, REPORT, IDENTITY = "update", "report", "identity"
ENCODER, TIES = "encoder", "ties"
CLAIMS = ("reward", "quality", "n_samples")


class ProtocolError(ValueError):
    """A message that does not hold what this protocol says (the text names the part)."""


def _config(cfg: TrainConfig, run_uid: str, **extra: int | str) -> ConfigRecord:
    return ConfigRecord({"run": run_uid, "train": json.dumps(cfg.to_dict()), **extra})


def read_config(content: RecordDict) -> tuple[str, TrainConfig, ConfigRecord]:
    """The run id, the training configuration and the whole config record of a message from
    the server."""
    try:
        rec = content.config_records[CONFIG]
        return str(rec["run"]), TrainConfig.from_dict(json.loads(str(rec["train"]))), rec
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(f"the server's message has no usable {CONFIG!r} record "
                            f"({type(exc).__name__}: {exc})") from None


# ---------------------------------------------------------------------------- hello
def hello(cfg: TrainConfig, run_uid: str) -> RecordDict:
    return RecordDict({CONFIG: _config(cfg, run_uid)})


def identity(name: str, obs_dim: int) -> RecordDict:
    return RecordDict({IDENTITY: ConfigRecord({"mg": name, "obs_dim": int(obs_dim)})})


def read_identity(content: RecordDict) -> tuple[str, int]:
    try:
        rec = content.config_records[IDENTITY]
        return str(rec["mg"]), int(rec["obs_dim"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(f"a hello reply without an identity ({exc})") from None


# ---------------------------------------------------------------------------- a round
def broadcast(cfg: TrainConfig, run_uid: str, r: int, global_vec: np.ndarray,
              schedule: np.ndarray) -> RecordDict:
    """Round ``r``'s message to every MG."""
    return RecordDict({
        GLOBAL: ArrayRecord({ENCODER: Array(np.asarray(global_vec, np.float32))}),
        SCHEDULE: ArrayRecord({TIES: Array(np.asarray(schedule, np.float64))}),
        CONFIG: _config(cfg, run_uid, round=int(r))})


def read_broadcast(content: RecordDict) -> tuple[int, np.ndarray, np.ndarray]:
    """``(round, Phi^r, schedule)`` of a train message."""
    try:
        r = int(content.config_records[CONFIG]["round"])
        phi = content.array_records[GLOBAL][ENCODER].numpy()
        schedule = content.array_records[SCHEDULE][TIES].numpy()
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(f"a train message without its round, encoder or schedule "
                            f"({type(exc).__name__}: {exc})") from None
    return r, phi, schedule


def upload(update: np.ndarray, report: ClientReport) -> RecordDict:
    """A client's reply to a train message: its encoder update and three claims only."""
    return RecordDict({
        UPDATE: ArrayRecord({ENCODER: Array(np.ascontiguousarray(update, np.float32))}),
        REPORT: MetricRecord({k: float(getattr(report, k)) for k in CLAIMS})})


def read_upload(content: RecordDict) -> tuple[np.ndarray | None, ClientReport]:
    """The update (``None`` if there is none) and the claims (NaN where missing) of a reply."""
    try:
        arrays = content.array_records[UPDATE]
        update = arrays[ENCODER].numpy() if len(arrays) == 1 else None
    except Exception:              # anything a malformed record raises: no usable update
        update = None
    claims = {}
    for k in CLAIMS:
        try:
            v = float(content.metric_records[REPORT][k])
        except Exception:           # missing or not a number: a claim the rule refuses
            v = math.nan
        claims[k] = v
    return update, ClientReport(**claims)


# ---------------------------------------------------------------------------- the end
def final(cfg: TrainConfig, run_uid: str, rounds: int, global_vec: np.ndarray) -> RecordDict:
    return RecordDict({
        GLOBAL: ArrayRecord({ENCODER: Array(np.asarray(global_vec, np.float32))}),
        CONFIG: _config(cfg, run_uid, rounds=int(rounds))})


def read_final(content: RecordDict) -> tuple[int, np.ndarray]:
    try:
        return (int(content.config_records[CONFIG]["rounds"]),
                content.array_records[GLOBAL][ENCODER].numpy())
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(f"a final message without the rounds or the encoder ({exc})") \
            from None
