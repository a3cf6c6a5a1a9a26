"""N copies of the cluster environment, run side by side in worker processes.

SuperSuit cannot vectorise this environment (its agents' action spaces differ in size), so this
is ours: :class:`VectorCluster` starts ``n`` workers, each building its own environment from
the same options and the same detector calibration (calibrated once, in the parent).
``run(fn, per_copy)`` calls ``fn(env, *per_copy[j])`` in every copy's worker at once and
returns the results in copy order; ``start`` and ``finish`` are its two halves. The trainer's
rollouts are such a call (:func:`fedrl.agent.rollout.collect_episodes`): each worker runs its
share of a round's episodes and chooses its own actions, so the copies never wait for the
parent between steps. ``call(name, *args)`` runs a method of every copy's environment.
``n = 1`` runs the environment in this process, with the same interface.

Workers are started with the ``spawn`` method: ``fork`` after torch has started its thread pool
can deadlock a child for good (libgomp's state is copied mid-use; seen with SuperSuit's
``concat_vec_envs_v1`` inside the detector's autoencoder training). Each worker limits BLAS and
OpenMP to one thread (threadpoolctl): the environment's linear algebra is small, and two copies
on two cores would otherwise fight over threads. Workers ignore Ctrl-C from birth (SIGINT is
ignored while they start, a disposition the new interpreter keeps): the parent alone handles
it, writes its checkpoint and closes them, with no traceback from each worker.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import threading
import traceback
from collections.abc import Callable, Sequence
from contextlib import contextmanager


@contextmanager
def _sigint_ignored():
    """SIGINT ignored inside the block (main thread only: elsewhere nothing changes), so that
    processes started in it ignore Ctrl-C from their first instruction."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _worker(conn, env_kwargs: dict) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the parent's to handle
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except ImportError:                      # pragma: no cover - a dependency
        pass
    from fedrl.env import make_env
    try:
        env = make_env(**env_kwargs)
    except Exception:                        # report the failure instead of hanging
        conn.send(("error", traceback.format_exc()))
        conn.close()
        return
    conn.send(("ready", None))
    while True:
        try:
            cmd, data = conn.recv()
        except EOFError:
            break
        try:
            if cmd == "call":
                name, args = data
                out = getattr(env, name)(*args)
            elif cmd == "run":
                fn, args = data
                out = fn(env, *args)
            elif cmd == "close":
                conn.send(("closed", None))
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
            conn.send(("ok", out))
        except (BrokenPipeError, EOFError):     # the parent is gone: nothing to report to
            break
        except Exception:
            try:
                conn.send(("error", traceback.format_exc()))
            except (BrokenPipeError, EOFError):
                break
    conn.close()


class WorkerError(RuntimeError):
    """An environment raised in a worker process (the message carries its traceback)."""


class VectorCluster:
    """``n`` cluster environments built from ``env_kwargs`` (``make_env``'s arguments; pass the
    calibration state so that no worker calibrates on its own)."""

    def __init__(self, env_kwargs: dict, n: int = 1) -> None:
        if n < 1:
            raise ValueError(f"the number of environment copies must be >= 1, got {n}")
        self.n = n
        self.env_kwargs = dict(env_kwargs)
        self._local = None
        self._pending: tuple | None = None     # the in-process copy's call, started not run
        self._conns = []
        self._procs = []
        if n == 1:
            from fedrl.env import make_env
            self._local = make_env(**self.env_kwargs)
            return
        ctx = mp.get_context("spawn")
        for _ in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, self.env_kwargs),
                               daemon=True)
            with _sigint_ignored():
                proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
        for conn in self._conns:
            self._receive(conn)

    @property
    def local(self):
        """The in-process environment (``n = 1``), else None."""
        return self._local

    def _receive(self, conn):
        status, payload = conn.recv()
        if status == "error":
            self.close()
            raise WorkerError(f"an environment worker failed:\n{payload}")
        return payload

    def _broadcast(self, cmd: str, per_copy: Sequence) -> list:
        for conn, data in zip(self._conns, per_copy):
            conn.send((cmd, data))
        return [self._receive(conn) for conn in self._conns]

    def start(self, fn: Callable, per_copy: Sequence[tuple]) -> None:
        """Start ``fn(env, *per_copy[j])`` on every copy ``j`` and return at once (``fn`` a
        module-level function, pickled by name); :meth:`finish` collects the results."""
        if len(per_copy) != self.n:
            raise ValueError(f"{self.n} argument tuples needed, got {len(per_copy)}")
        if self._local is not None:
            self._pending = (fn, tuple(per_copy[0]))
            return
        for conn, args in zip(self._conns, per_copy):
            conn.send(("run", (fn, tuple(args))))

    def finish(self) -> list:
        """The results of the call :meth:`start` started, in copy order."""
        if self._local is not None:
            fn, args = self._pending
            self._pending = None
            return [fn(self._local, *args)]
        return [self._receive(conn) for conn in self._conns]

    def run(self, fn: Callable, per_copy: Sequence[tuple]) -> list:
        """``fn(env, *per_copy[j])`` on every copy ``j`` at once; the results in copy order."""
        self.start(fn, per_copy)
        return self.finish()

    def call(self, name: str, *args) -> list:
        """A method of every copy's environment (e.g. ``set_tie_schedule``)."""
        if self._local is not None:
            return [getattr(self._local, name)(*args)]
        return self._broadcast("call", [(name, args)] * self.n)

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close", None))
                # a call still in flight (Ctrl-C between start and finish) answers first
                while conn.recv()[0] != "closed":
                    pass
            except (OSError, EOFError, BrokenPipeError):
                pass
            conn.close()
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []

    def __enter__(self) -> VectorCluster:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
