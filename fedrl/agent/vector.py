"""N copies of the cluster environment, run side by side in worker processes.

SuperSuit cannot vectorise this environment (its agents' action spaces differ in size), so this
is ours: :class:`VectorCluster` starts ``n`` workers, each building its own environment from
the same options and the same detector calibration (calibrated once, in the parent).
``run(fn, per_copy)`` calls ``fn(env, *per_copy[j])`` in every copy's worker at once and
returns the results in copy order; ``start`` and ``finish`` are its two halves. The trainer's
rollouts are such a call (:func:`fedrl.agent.rollout.collect_episodes`): each worker runs its
share of a round's episodes and chooses its own actions, so the copies never wait for the
parent between steps; so are the clients' PPO updates
(:func:`fedrl.agent.ppo.update_elsewhere`) and an evaluation's policies. Messages are plain
pickles (:func:`_send`): nothing is shared between the processes. ``call(name, *args)`` runs a
method of every copy's environment. ``n = 1`` runs the environment in this process, with the
same interface.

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
import pickle
import signal
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from contextlib import contextmanager


def _send(conn, obj) -> None:
    """``obj`` through the pipe as a plain pickle. Not ``conn.send``: once torch is imported,
    multiprocessing's pickler moves every tensor it sends into shared memory, in place, and the
    receiver maps the same storage, so a worker's update would write into the trainer's model
    and a policy sent for a rollout would stay shared. A plain pickle copies the bytes: what a
    worker receives is its own, and what comes back is loaded explicitly."""
    conn.send_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _recv(conn):
    return pickle.loads(conn.recv_bytes())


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
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the parent's to handle,
    signal.signal(signal.SIGTERM, signal.SIG_IGN)    # and so is SIGTERM to the whole group
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except ImportError:                      # pragma: no cover - a dependency
        pass
    from fedrl.env import make_env
    try:
        env = make_env(**env_kwargs)
    except Exception:                        # report the failure instead of hanging
        _send(conn, ("error", traceback.format_exc()))
        conn.close()
        return
    _send(conn, ("ready", None))
    while True:
        try:
            cmd, data = _recv(conn)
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
                _send(conn, ("closed", None))
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
            _send(conn, ("ok", out))
        except (BrokenPipeError, EOFError):     # the parent is gone: nothing to report to
            break
        except Exception:
            try:
                _send(conn, ("error", traceback.format_exc()))
            except (BrokenPipeError, EOFError):
                break
    conn.close()


CLOSE_GRACE_S = 10.0      # how long close() waits for a call in flight before terminating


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
        status, payload = _recv(conn)
        if status == "error":
            self.close()
            raise WorkerError(f"an environment worker failed:\n{payload}")
        return payload

    def _broadcast(self, cmd: str, per_copy: Sequence) -> list:
        for conn, data in zip(self._conns, per_copy):
            _send(conn, (cmd, data))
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
            _send(conn, ("run", (fn, tuple(args))))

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

    def close(self, grace: float = CLOSE_GRACE_S) -> None:
        """End every worker. A call still in flight (Ctrl-C between :meth:`start` and
        :meth:`finish`) may finish within ``grace`` seconds and its answer is drained; a
        worker still busy after that, or whose pipe was left mid-message, is terminated (a
        worker holds nothing that a run needs: the trainer has every state)."""
        deadline = time.monotonic() + grace
        answered = []
        for conn in self._conns:
            closed = False
            try:
                _send(conn, ("close", None))
                wait = max(0.0, deadline - time.monotonic())
                while not closed and conn.poll(wait):
                    closed = _recv(conn)[0] == "closed"
                    wait = max(1.0, deadline - time.monotonic())   # "closed" comes right after
            except Exception:               # a broken or half-read pipe: terminate below
                pass
            answered.append(closed)
            conn.close()
        for proc, closed in zip(self._procs, answered):
            proc.join(timeout=5.0 if closed else 0.1)     # one that said "closed" is exiting
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5.0)
        self._conns, self._procs = [], []

    def __enter__(self) -> VectorCluster:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
