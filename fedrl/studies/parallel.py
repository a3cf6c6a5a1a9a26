"""A study's training runs, several at a time, each in its own worker process.

The runs of a study are independent (each is one configuration, one seed), so on a machine with
more cores than one run uses they can train side by side: :func:`train_runs` starts up to
``jobs`` worker processes, each taking the next unfinished run and training it through the same
:meth:`RunStore.run` as the serial path (so a run trained here is bit-for-bit the run a serial
study makes, and the study that follows finds it finished and reuses it). Progress is the rows
in each run's ``metrics.jsonl``, polled; a worker that fails sends its error back and the
others finish their runs before it is raised; Ctrl-C reaches the workers, each checkpoints its
last finished round, and the same command resumes.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import time

from fedrl.studies.runs import Notify, Progress, RunStore
from fedrl.train.config import TrainConfig

POLL_S = 0.5


class StudyRunError(RuntimeError):
    """A worker's run ended in an error: the run's folder and the error's message."""


def _worker(root: str, cfg: dict, envs: int, probes: list[str], conn) -> None:
    """Train one run in this process and send back how it ended."""
    from fedrl.studies.paper import AggregationProbe

    try:
        config = TrainConfig.from_dict(cfg)
        store = RunStore(root, envs=envs)
        recorders = ({"aggregation": AggregationProbe}
                     if config.key() in probes else None)
        store.run(config, recorders=recorders)
        conn.send(("ok", ""))
    except KeyboardInterrupt:
        conn.send(("interrupted", ""))
    except BaseException as exc:           # any error, named for the parent to raise
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def train_runs(store: RunStore, configs: list[TrainConfig], *, jobs: int,
               probed: set[str] | frozenset[str] = frozenset(),
               progress: Progress | None = None, notify: Notify | None = None,
               context: str = "spawn") -> list[str]:
    """Train the unfinished runs among ``configs``, ``jobs`` at a time in worker processes
    (each with ``store.envs`` environment workers of its own); returns the folders trained.

    ``probed``: the keys of the runs that train with the aggregation probe (the Byzantine
    study's attack runs; :func:`fedrl.studies.paper.probed_keys`). ``progress("round", n)`` is
    called as the runs' rounds finish. Raises :class:`StudyRunError` for the first run that failed,
    once every other worker has ended; re-raises ``KeyboardInterrupt`` after the workers
    have checkpointed.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    todo = [c for c in configs if not store.is_finished(c)]
    ctx = mp.get_context(context)
    active: dict[str, tuple] = {}            # folder -> (process, connection, rows counted)
    failures: list[str] = []
    trained: list[str] = []

    def count(folder: str) -> int:
        path = store.root / "runs" / folder / "metrics.jsonl"
        try:
            with open(path, "rb") as fh:
                return sum(1 for line in fh if line.strip())
        except OSError:
            return 0

    def report(folder: str) -> None:
        proc, conn, seen = active[folder]
        now = count(folder)
        if now > seen:
            if progress is not None:
                progress("round", now - seen)
            active[folder] = (proc, conn, now)

    def reap(folder: str) -> None:
        proc, conn, _ = active[folder]
        proc.join()
        report(folder)
        status, message = conn.recv() if conn.poll() else ("error", "the worker died "
                                                            f"(exit code {proc.exitcode})")
        conn.close()
        del active[folder]
        if status == "ok":
            trained.append(folder)
        elif status == "error":
            failures.append(f"{folder}: {message}")

    def start(cfg: TrainConfig) -> None:
        folder = store.folder(cfg).root.name
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_worker, name=f"brfed-study-{folder}",
                           args=(str(store.root), cfg.to_dict(), store.envs, sorted(probed),
                                 child))
        proc.start()
        child.close()
        active[folder] = (proc, parent, 0)
        if notify is not None:
            notify(f"training {folder} ({len(active)} of {jobs} workers busy)")

    queue = list(todo)
    try:
        while queue or active:
            while queue and len(active) < jobs and not failures:
                start(queue.pop(0))
            if failures:
                queue.clear()
            time.sleep(POLL_S)
            for folder in list(active):
                report(folder)
                if not active[folder][0].is_alive():
                    reap(folder)
    except KeyboardInterrupt:
        # Ctrl-C in a terminal reaches the workers too; a signal sent to this process alone
        # is passed on, and each worker checkpoints its last finished round before it ends
        for proc, _, _ in active.values():
            if proc.is_alive():
                _interrupt(proc)
        for proc, conn, _ in active.values():
            proc.join()
            conn.close()
        raise
    if failures:
        raise StudyRunError(failures[0] + (f" (and {len(failures) - 1} more)"
                                       if len(failures) > 1 else ""))
    return trained


def _interrupt(proc) -> None:
    """SIGINT to a worker process (a no-op if it has ended)."""
    with contextlib.suppress(ProcessLookupError):        # it ended meanwhile
        os.kill(proc.pid, signal.SIGINT)

