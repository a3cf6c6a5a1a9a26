"""The Flower strategy's bookkeeping on an in-memory grid (no Ray, no SuperLink): which node is
which MG, MGs that never answer within the round's timeout or whose ClientApp fails, the
minimum number of uploads, the run folder's rows and checkpoints."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import pytest

pytest.importorskip("flwr")

from flwr.app import Error, Message, RecordDict  # noqa: E402
from flwr.serverapp import Grid  # noqa: E402

from fedrl.federation.aggregation import ClientReport  # noqa: E402
from fedrl.flower import protocol  # noqa: E402
from fedrl.flower.server import BrFedStrategy  # noqa: E402
from fedrl.train.config import TrainConfig  # noqa: E402
from fedrl.train.loop import initial_encoder  # noqa: E402
from fedrl.train.runfolder import RunFolder  # noqa: E402

OBS = 10
Reply = Callable[[Message], Message | None]


class MemoryGrid(Grid):
    """Nodes answered by functions: ``None`` is a reply that never comes within the timeout."""

    def __init__(self, nodes: dict[int, Reply]) -> None:
        self.nodes = nodes

    def set_run(self, run_id: int) -> None:
        self._run_id = run_id

    @property
    def run(self):
        raise NotImplementedError

    def create_message(self, content, message_type, dst_node_id, group_id, ttl=None):
        return Message(content, dst_node_id=dst_node_id, message_type=message_type)

    def get_node_ids(self) -> Iterable[int]:
        return list(self.nodes)

    def get_nodes(self):
        return []

    def push_messages(self, messages):
        raise NotImplementedError

    def pull_messages(self, message_ids):
        raise NotImplementedError

    def send_and_receive(self, messages, *, timeout=None):
        out = []
        for m in messages:
            rep = self.nodes[m.metadata.dst_node_id](m)
            if rep is not None:
                out.append(rep)
        return out


def _mg(name: str, *, obs_dim: int = OBS, silent_from: int | None = None,
        fail: bool = False) -> Reply:
    """An MG that uploads ``0.1 * (its number)`` everywhere; silent from round ``silent_from``
    on, or failing every round."""
    value = 0.1 * int(name.split("_")[1])

    def reply(m: Message) -> Message | None:
        kind = m.metadata.message_type
        if kind == protocol.HELLO:
            return Message(protocol.identity(name, obs_dim), reply_to=m)
        if kind == protocol.TRAIN:
            r, phi, schedule = protocol.read_broadcast(m.content)
            assert schedule.shape[:2] == (4, 4)
            if silent_from is not None and r >= silent_from:
                return None
            if fail:
                return Message(Error(code=0, reason="ClientApp raised"), reply_to=m)
            report = ClientReport(reward=1.0, quality=0.5, n_samples=8.0)
            return Message(protocol.upload(np.full(phi.size, value, np.float32), report),
                           reply_to=m)
        return Message(RecordDict(), reply_to=m)
    return reply


@pytest.fixture(autouse=True)
def _a_server_task(monkeypatch):
    """What Flower sets in a ServerApp's process before messages are made (restored after)."""
    from flwr.supercore.task_identity import TaskIdentity
    for name, value in (("_run_id", 7), ("_node_id", 0), ("_task_id", 1)):
        monkeypatch.setattr(TaskIdentity, name, value)


def _cfg(**kw) -> TrainConfig:
    return TrainConfig(ties="scheduled", aggregator="fedavg", hidden=(6,), embed=3,
                       env={"k_steps": 4}, **kw)


def test_absent_and_failing_mgs_are_recorded_and_the_round_completes(tmp_path):
    cfg = _cfg(rounds=3)
    run = RunFolder(tmp_path / "run")
    run.check_fresh()
    # node ids in another order than the MGs: the hello tells which is which
    grid = MemoryGrid({40: _mg("mg_4", fail=True), 10: _mg("mg_2"), 30: _mg("mg_1"),
                       20: _mg("mg_3", silent_from=1)})
    strategy = BrFedStrategy(cfg, run, min_clients=2, round_timeout=5.0)
    phi = strategy.execute(grid)
    assert strategy.nodes == {30: "mg_1", 10: "mg_2", 20: "mg_3", 40: "mg_4"}
    rows = run.read_metrics()
    assert [r["round"] for r in rows] == [0, 1, 2]
    assert rows[0]["aggregation"]["clients"] == ["mg_1", "mg_2", "mg_3"]
    assert rows[0]["aggregation"]["absent"] == {"mg_4": "error: ClientApp raised"}
    assert rows[1]["aggregation"]["absent"] == {"mg_3": "no reply within 5 s",
                                                "mg_4": "error: ClientApp raised"}
    assert [r["aggregation"]["n_absent"] for r in rows] == [1, 2, 2]
    # fedavg of what arrived: (0.1 + 0.2 + 0.3) / 3, then (0.1 + 0.2) / 2 twice
    phi0 = initial_encoder(cfg, OBS)
    assert phi == pytest.approx(phi0 + 0.2 + 0.15 + 0.15, abs=1e-6)
    ckpt = run.latest_checkpoint()
    assert ckpt[0] == 3 and np.array_equal(ckpt[1]["global"], phi)
    assert ckpt[1]["nodes"] == strategy.nodes


def test_too_few_uploads_leave_the_encoder_and_mismatched_mgs_are_refused(tmp_path):
    cfg = _cfg(rounds=2)
    grid = MemoryGrid({1: _mg("mg_1"), 2: _mg("mg_2", silent_from=0),
                       3: _mg("mg_3", silent_from=0), 4: _mg("mg_4", silent_from=1)})
    strategy = BrFedStrategy(cfg, None, min_clients=2)
    phi = strategy.execute(grid)
    first, second = strategy.rows
    assert "error" not in first["aggregation"]
    assert "the round needs 2" in second["aggregation"]["error"]
    assert phi == pytest.approx(initial_encoder(cfg, OBS) + 0.25, abs=1e-6)   # round 0 only
    bad = MemoryGrid({1: _mg("mg_1"), 2: _mg("mg_2", obs_dim=OBS + 1), 3: _mg("mg_3"),
                      4: _mg("mg_4")})
    with pytest.raises(RuntimeError, match="different input sizes"):
        BrFedStrategy(cfg, None).execute(bad)
    with pytest.raises(ValueError, match="ties scheduled"):
        BrFedStrategy(TrainConfig(), None)
