"""A study's training work, several pieces at a time, each in its own worker process.

The runs of a study are independent (each is one configuration, one seed), and so are the
cross-MG transfers of the FL / Non-FL study (one fresh head on one frozen encoder each). On a
machine with more cores than one run uses they can train side by side: :func:`train_runs` and
:func:`train_transfers` start up to ``jobs`` worker processes, each taking the next unfinished
piece and making it through the same :class:`RunStore` calls as the serial path (so what is
made here is bit-for-bit what a serial study makes, and the study that follows finds it done
and reuses it). Progress is the rows in each run's ``metrics.jsonl``, polled, and the
transfers finished; a worker that fails sends its error back and the others finish theirs
before it is raised; Ctrl-C reaches the workers (a signal sent to this process alone is passed
on), each keeps its last finished round, and the same command resumes.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fedrl.studies.runs import Notify, Progress, RunStore
from fedrl.train.config import TrainConfig

if TYPE_CHECKING:                 # hints only: a worker imports the studies when it runs
    from fedrl.studies.paper import Settings

POLL_S = 0.5


class StudyRunError(RuntimeError):
    """A worker's piece ended in an error: the run's folder (and transfer) and the message."""


@dataclass(frozen=True)
class Task:
    """One piece of a study's work: train the run of ``cfg`` (with the aggregation probe if
    ``probe``), or, with ``transfer = (src, dst)``, that run's cross-MG transfer under
    ``settings`` (:func:`fedrl.studies.paper._transfer`)."""

    cfg: dict
    probe: bool = False
    transfer: tuple[int, int] | None = None
    settings: Settings | None = None


def _stop_once(signum, frame) -> None:
    """A worker's SIGTERM or SIGINT: end the task as Ctrl-C would, once (the parent's own
    SIGTERM that follows a Ctrl-C of the whole group must not cut the report short)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def _worker(root: str, envs: int, task: Task, conn) -> None:
    """Do one task in this process and send back how it ended."""
    signal.signal(signal.SIGTERM, _stop_once)
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:   # ignored in a background job
        signal.signal(signal.SIGINT, _stop_once)
    try:
        from fedrl.studies.paper import AggregationProbe, _transfer

        store = RunStore(root, envs=envs)
        config = TrainConfig.from_dict(task.cfg)
        if task.transfer is None:
            store.run(config, recorders={"aggregation": AggregationProbe} if task.probe
                      else None)
        else:
            _transfer(store, store.run(config), *task.transfer, task.settings)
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
    called as the runs' rounds finish. Raises :class:`StudyRunError` for the first run that
    failed, once every other worker has ended; re-raises ``KeyboardInterrupt`` after the
    workers have ended.
    """
    tasks = {store.folder(c).root.name: Task(c.to_dict(), probe=c.key() in probed)
             for c in configs if not store.is_finished(c)}
    return _pool(store, tasks, jobs=jobs, progress=progress, notify=notify, context=context)


def train_transfers(store: RunStore, transfers: list[tuple[TrainConfig, int, int]],
                    settings: Settings, *, jobs: int, progress: Progress | None = None,
                    notify: Notify | None = None, context: str = "spawn") -> list[str]:
    """Make the cross-MG transfers ``(run config, src, dst)`` under ``settings`` not yet
    cached, ``jobs`` at a time (the runs must be finished); ``progress("transfer", 1)`` as
    each ends. Errors and Ctrl-C as :func:`train_runs`."""
    from fedrl.studies.paper import transfer_path

    tasks = {}
    for cfg, src, dst in transfers:
        if not store.is_finished(cfg):
            raise StudyRunError(f"{store.folder(cfg).root.name}: the run is not finished, "
                                "its transfers cannot be made")
        if not transfer_path(store.folder(cfg).root, src, dst, settings).exists():
            tasks[f"{store.folder(cfg).root.name} transfer {src}->{dst}"] = \
                Task(cfg.to_dict(), transfer=(src, dst), settings=settings)
    return _pool(store, tasks, jobs=jobs, progress=progress, notify=notify, context=context)


def _died(exitcode: int | None) -> str:
    """How a worker that sent nothing back ended (a negative exit code is a signal's)."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"the worker was killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            pass
    return f"the worker died (exit code {exitcode})"


def _pool(store: RunStore, tasks: dict[str, Task], *, jobs: int, progress: Progress | None,
          notify: Notify | None, context: str) -> list[str]:
    """Do ``tasks`` (name -> task) at most ``jobs`` at a time; the names of those done."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    ctx = mp.get_context(context)
    active: dict[str, list] = {}             # name -> [process, connection, rows counted]
    failures: list[str] = []
    done: list[str] = []

    def rows(name: str) -> int:
        path = store.root / "runs" / name / "metrics.jsonl"
        try:
            with open(path, "rb") as fh:
                return sum(1 for line in fh if line.strip())
        except OSError:
            return 0

    def report(name: str) -> None:
        if tasks[name].transfer is not None:
            return
        now = rows(name)
        if now > active[name][2]:
            if progress is not None:
                progress("round", now - active[name][2])
            active[name][2] = now

    def reap(name: str) -> None:
        proc, conn, _ = active[name]
        proc.join()
        report(name)
        try:
            status, message = conn.recv() if conn.poll() else ("error", _died(proc.exitcode))
        except (EOFError, OSError):          # the pipe closed with nothing (whole) in it
            status, message = "error", _died(proc.exitcode)
        conn.close()
        del active[name]
        if status == "ok":
            done.append(name)
            if tasks[name].transfer is not None and progress is not None:
                progress("transfer", 1)
        elif status == "error":
            failures.append(f"{name}: {message}")
        elif status == "interrupted":            # a signal sent to the worker alone
            failures.append(f"{name}: the worker was interrupted (SIGINT or SIGTERM)")

    def start(name: str) -> None:
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_worker, name=f"brfed-study-{name}",
                           args=(str(store.root), store.envs, tasks[name], child))
        proc.start()
        child.close()
        active[name] = [proc, parent, 0]
        if notify is not None:
            notify(f"training {name} ({len(active)} of {jobs} workers busy)")

    queue = list(tasks)
    try:
        while queue or active:
            while queue and len(active) < jobs and not failures:
                start(queue.pop(0))
            if failures:
                queue.clear()
            time.sleep(POLL_S)
            for name in list(active):
                report(name)
                if not active[name][0].is_alive():
                    reap(name)
    except KeyboardInterrupt:
        for proc, _, _ in active.values():
            if proc.is_alive():
                with contextlib.suppress(ProcessLookupError):      # it ended meanwhile
                    os.kill(proc.pid, signal.SIGTERM)   # SIGINT may be ignored (nohup &)
        for proc, conn, _ in active.values():
            proc.join()
            conn.close()
        raise
    if failures:
        raise StudyRunError(failures[0] + (f" (and {len(failures) - 1} more)"
                                           if len(failures) > 1 else ""))
    return done
