"""N copies of the cluster environment, stepped side by side in worker processes.

SuperSuit cannot vectorise this environment (its agents' action spaces differ in size), so this
is ours: :class:`VectorCluster` starts ``n`` workers, each building its own environment from
the same options and the same detector calibration (calibrated once, in the parent):
``reset(seeds)`` takes and returns one entry per copy, ``send_step(j, action)`` starts copy
``j``'s step and ``recv_step(j)`` collects it, so that the caller can choose one copy's actions
while the others step. ``n = 1`` runs the environment in this process, with the same interface.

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
from collections.abc import Sequence
from contextlib import contextmanager


def _slim(out, keys):
    """A step's 5-tuple with every agent's infos cut down to ``keys`` (less to pickle)."""
    if keys is None:
        return out
    obs, rew, term, trunc, infos = out
    return obs, rew, term, trunc, {a: {k: i[k] for k in keys if k in i} for a, i in infos.items()}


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


def _worker(conn, env_kwargs: dict, info_keys) -> None:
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
            if cmd == "reset":
                out = env.reset(seed=data)
            elif cmd == "step":
                out = _slim(env.step(data), info_keys)
            elif cmd == "call":
                name, args = data
                out = getattr(env, name)(*args)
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
    calibration state so that no worker calibrates on its own). ``info_keys`` keeps only those
    entries of every agent's infos (the rest of a step's infos is not sent back)."""

    def __init__(self, env_kwargs: dict, n: int = 1,
                 info_keys: tuple[str, ...] | None = None) -> None:
        if n < 1:
            raise ValueError(f"the number of environment copies must be >= 1, got {n}")
        self.n = n
        self.info_keys = info_keys
        self.env_kwargs = dict(env_kwargs)
        self._local = None
        self._pending: dict | None = None      # the in-process copy's action, sent not stepped
        self._conns = []
        self._procs = []
        if n == 1:
            from fedrl.env import make_env
            self._local = make_env(**self.env_kwargs)
            return
        ctx = mp.get_context("spawn")
        for _ in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, self.env_kwargs, info_keys),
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

    def reset(self, seeds: Sequence[int]) -> list:
        """``env.reset(seed=s)`` on every copy: a list of ``(obs, infos)``."""
        if len(seeds) != self.n:
            raise ValueError(f"{self.n} seeds needed, got {len(seeds)}")
        if self._local is not None:
            return [self._local.reset(seed=int(seeds[0]))]
        return self._broadcast("reset", [int(s) for s in seeds])

    def send_step(self, j: int, action: dict) -> None:
        """Start ``env.step(action)`` on copy ``j`` and return at once; :meth:`recv_step`
        collects it. While copy ``j`` steps in its worker the caller can choose the next copy's
        actions: the rollout overlaps acting with stepping instead of alternating them."""
        if self._local is not None:
            self._pending = action
            return
        self._conns[j].send(("step", action))

    def recv_step(self, j: int) -> tuple:
        """The 5-tuple of the step :meth:`send_step` started on copy ``j``."""
        if self._local is not None:
            return _slim(self._local.step(self._pending), self.info_keys)
        return self._receive(self._conns[j])

    def call(self, name: str, *args) -> list:
        """A method of every copy's environment (e.g. ``islanding_statistics``)."""
        if self._local is not None:
            return [getattr(self._local, name)(*args)]
        return self._broadcast("call", [(name, args)] * self.n)

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close", None))
                # a step still in flight (Ctrl-C between send_step and recv_step) answers first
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
