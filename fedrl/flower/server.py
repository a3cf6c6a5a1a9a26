"""The Flower ``ServerApp`` of BR-FedMAPPO: a ``Strategy`` around the in-process server code.

:class:`BrFedStrategy` does no aggregation of its own: every round it hands the uploads that
arrived to :meth:`fedrl.train.server.Server.federate` -- ``make_aggregator`` of the configured
rule, the simulated Byzantine clients, the DP accountant, exactly as the in-process trainer --
and writes the run folder: the metrics row of the round and the server's checkpoint
(``round_NNNN.pt``: ``Phi^{r+1}``, the accountant, the MGs' nodes).

A round: ``hello`` (once: which node is which MG, and that every MG builds an encoder of the
same input size), then per round a ``train`` message to every MG with ``Phi^r`` and the
published tie schedule (:func:`fedrl.train.server.tie_schedule`), then ``final`` with
``Phi^R``. Replies that are errors, or that never came within the round's timeout, make the
MG absent for the round (``aggregation.absent``: MG -> why); uploads that are not a finite
float vector of the encoder's size are rejected by the rule (``aggregation.rejected``,
``n_rejected``) and the round completes with the others.

The server knows nothing of a client but its upload. When the clients' own records are on a
disk the server reads (``client_records``: the simulation engine, one machine), the row also
holds each MG's detection metrics and PPO statistics, as the in-process row does.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import Strategy

from fedrl.flower import protocol
from fedrl.train.config import TrainConfig
from fedrl.train.runfolder import RunFolder
from fedrl.train.server import Server, Upload, merge_row, server_row, tie_schedule

Tap = Callable[[str, RecordDict], None]


class BrFedStrategy(Strategy):
    """The run's server: which node is which MG, ``Phi^r`` and the run folder.

    ``tap(mg, content)`` sees every reply's content as it arrived (a test of what leaves a
    client). ``on_round(row)`` is called with every metrics row. ``resume`` is a checkpoint of
    this strategy (:meth:`state_dict`): the run continues after its last round, with its run
    id (the MGs find their states of that round). ``rounds`` stops after that many more
    rounds, without the final step (as ``Trainer.train(rounds)``)."""

    def __init__(self, cfg: TrainConfig, run: RunFolder | None = None, *,
                 run_uid: str | None = None, client_records: str | Path | None = None,
                 round_timeout: float = 3600.0, min_clients: int | None = None,
                 tap: Tap | None = None, on_round: Callable[[dict], None] | None = None,
                 resume: dict | None = None, rounds: int | None = None) -> None:
        if cfg.mode != "fl" or cfg.ties != "scheduled" or cfg.critic != "private":
            raise ValueError("the Flower engine runs mode fl with ties scheduled and the "
                             "private critic (each MG steps its own microgrid)")
        if resume is not None and (resume.get("engine") != "flower" or
                                   TrainConfig.from_dict(resume["config"]).key() != cfg.key()):
            raise ValueError("resume needs a checkpoint of a Flower run of this configuration")
        self.cfg = cfg
        self.run = run
        self.resume = resume
        self.done = 0 if resume is None else int(resume["rounds_done"])
        self.limit = rounds
        self.run_uid = resume["run_uid"] if resume is not None else \
            (run_uid or uuid.uuid4().hex[:12])
        self.client_records = None if client_records is None else Path(client_records)
        self.round_timeout = float(round_timeout)
        self.min_clients = len(cfg.client_names()) if min_clients is None else int(min_clients)
        self.tap = tap
        self.on_round = on_round
        self.nodes: dict[int, str] = {}           # node id -> MG
        self.server: Server | None = None
        self.rows: list[dict] = []
        self._t0 = 0.0

    # ------------------------------------------------------------------ the MGs
    def meet(self, grid: Grid, wait_s: float = 600.0) -> np.ndarray:
        """Wait for every MG's node, learn which is which, and return ``Phi^0``."""
        from fedrl.train.loop import initial_encoder
        names = self.cfg.client_names()
        deadline = time.monotonic() + wait_s
        ids: list[int] = []
        while time.monotonic() < deadline:
            ids = sorted(grid.get_node_ids())
            if len(ids) >= len(names):
                break
            time.sleep(0.5)
        if len(ids) < self.min_clients:
            raise RuntimeError(f"{len(ids)} SuperNodes connected within {wait_s:.0f} s, the "
                               f"run needs {self.min_clients}")
        hello = protocol.hello(self.cfg, self.run_uid)
        replies = grid.send_and_receive(
            [Message(hello, dst_node_id=i, message_type=protocol.HELLO) for i in ids],
            timeout=wait_s)
        dims = {}
        for rep in replies:
            if rep.has_error():
                continue
            mg, obs_dim = protocol.read_identity(rep.content)
            if mg in names and mg not in self.nodes.values():
                self.nodes[rep.metadata.src_node_id] = mg
                dims[mg] = obs_dim
        if len(self.nodes) < self.min_clients:
            raise RuntimeError(f"only {sorted(self.nodes.values())} answered, the run needs "
                               f"{self.min_clients} MGs")
        if len(set(dims.values())) != 1:
            raise RuntimeError(f"the MGs build encoders of different input sizes: {dims}")
        phi0 = initial_encoder(self.cfg, next(iter(dims.values())))
        self.server = Server(self.cfg, phi0)
        if self.resume is not None:
            self.server.load_state_dict(self.resume)
        return self.server.global_vec.copy()

    def _order(self) -> list[tuple[int, str]]:
        names = self.cfg.client_names()
        return sorted(self.nodes.items(), key=lambda kv: names.index(kv[1]))

    # ------------------------------------------------------------------ a round
    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                        grid: Grid) -> Iterable[Message]:
        """Round ``server_round - 1``'s ``Phi^r`` and tie schedule to every MG."""
        r = self.done + server_round - 1
        self._t0 = time.perf_counter()
        content = protocol.broadcast(self.cfg, self.run_uid, r, self.server.global_vec,
                                     tie_schedule(self.cfg, r))
        return [Message(content, dst_node_id=node, message_type=protocol.TRAIN)
                for node, _ in self._order()]

    def aggregate_train(self, server_round: int, replies: Iterable[Message]
                        ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The round's uploads to :meth:`Server.federate`; the metrics row and checkpoint."""
        cfg, r = self.cfg, self.done + server_round - 1
        got: dict[str, Message] = {}
        for rep in replies:
            mg = self.nodes.get(rep.metadata.src_node_id)
            if mg is not None:
                got[mg] = rep
        uploads, absent = [], {}
        for _, mg in self._order():
            rep = got.get(mg)
            if rep is None:
                absent[mg] = f"no reply within {self.round_timeout:g} s"
            elif rep.has_error():
                absent[mg] = f"error: {rep.error.reason}"
            else:
                if self.tap is not None:
                    self.tap(mg, rep.content)
                update, report = protocol.read_upload(rep.content)
                uploads.append(Upload(cfg.client_names().index(mg), mg, update, report))
        if len(uploads) < self.min_clients:
            agg = {"rule": cfg.aggregator, "clients": [u.name for u in uploads],
                   "absent": absent, "weights": [0.0] * len(uploads), "excluded": [],
                   "rejected": {}, "byzantine": [], "update_norm": 0.0, "upload_norms": [],
                   "reports": [], "n_rejected": 0, "n_absent": len(absent),
                   "error": f"{len(uploads)} uploads, the round needs {self.min_clients}"}
        else:
            agg = self.server.federate(r, uploads, absent)
        row = self._row(r, agg, [u.name for u in uploads])
        self.rows.append(row)
        if self.run is not None:
            self.run.append_metrics(row)
            self.run.save_checkpoint(r + 1, self.state_dict(r + 1))
        if self.on_round is not None:
            self.on_round(row)
        return (ArrayRecord({protocol.ENCODER: _array(self.server.global_vec)}),
                MetricRecord({"n_uploads": len(uploads), "n_rejected": agg["n_rejected"],
                              "n_absent": agg["n_absent"]}))

    def _row(self, r: int, agg: dict, reporting: list[str]) -> dict:
        """The metrics row: the server's knowledge, merged with the MGs' own records of the
        round when the server can read them."""
        per, ppo = {}, {}
        env_s = learn_s = 0.0
        if self.client_records is not None:
            for mg in reporting:
                path = self.client_records / mg / self.run_uid / "rounds" / f"{r:04d}.json"
                if path.exists():
                    rec = json.loads(path.read_text())
                    per[mg], ppo[mg] = rec["per"], rec["ppo"]
                    env_s, learn_s = max(env_s, rec["env_s"]), max(learn_s, rec["learn_s"])
        cfg = self.cfg
        timing = {"wall_s": time.perf_counter() - self._t0, "env_s": env_s, "learn_s": learn_s,
                  "env_steps_per_s": cfg.episodes * cfg.k_steps() / max(env_s, 1e-9)}
        row = server_row(r, agg, self.server.epsilon(), timing)
        return merge_row(row, per, ppo)

    def state_dict(self, rounds_done: int) -> dict:
        """The server's checkpoint: enough to continue the federation from this round."""
        return {"rounds_done": rounds_done, "engine": "flower", "run_uid": self.run_uid,
                "config": self.cfg.to_dict(), "nodes": dict(self.nodes),
                **self.server.state_dict()}

    # no federated evaluation: each MG judges its own policy (brfed evaluate)
    def configure_evaluate(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord,
                           grid: Grid) -> Iterable[Message]:
        return []

    def aggregate_evaluate(self, server_round: int, replies: Iterable[Message]
                           ) -> MetricRecord | None:
        return None

    def summary(self) -> None:
        from logging import INFO

        from flwr.supercore import log
        log(INFO, "\t├── BR-FedMAPPO: rule %s, %d MGs, %d rounds, ties scheduled",
            self.cfg.aggregator, len(self.cfg.client_names()), self.cfg.rounds)

    # ------------------------------------------------------------------ the run
    def execute(self, grid: Grid) -> np.ndarray:
        """The run on ``grid``: meet the MGs, the rounds still to do, and after the last one
        the final encoder to every MG (each writes its deployed model on its own disk).
        Returns the server's encoder."""
        phi = self.meet(grid)
        todo = self.cfg.rounds - self.done
        if self.limit is not None:
            todo = min(todo, self.limit)
        if self.run is not None and self.resume is not None:
            self.run.truncate_metrics(self.done)    # the rows after the checkpoint go
        if todo > 0:
            self.start(grid, ArrayRecord({protocol.ENCODER: _array(phi)}), num_rounds=todo,
                       timeout=self.round_timeout)
        if self.done + todo < self.cfg.rounds:
            return self.server.global_vec.copy()
        content = protocol.final(self.cfg, self.run_uid, self.cfg.rounds,
                                 self.server.global_vec)
        grid.send_and_receive([Message(content, dst_node_id=node, message_type=protocol.FINAL)
                               for node, _ in self._order()], timeout=self.round_timeout)
        return self.server.global_vec.copy()


def _array(vec: np.ndarray):
    from flwr.app import Array
    return Array(np.asarray(vec, np.float32))


def make_server_app(strategy: BrFedStrategy) -> ServerApp:
    """A ServerApp that runs ``strategy`` (:meth:`BrFedStrategy.execute`)."""
    app = ServerApp()

    @app.main()
    def main(grid: Grid, context: Context) -> None:
        strategy.execute(grid)

    return app
