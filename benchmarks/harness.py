"""The one timing harness every benchmark uses: ours and each peer interleaved in one process.

Rules it enforces (a sceptical reviewer's list):

* **Interleaved.** Each repetition draws one input and runs every contender on it, in a fixed
  order (``ours, peer1, peer2, ...``: A, B, A, B, ...) or, with ``order="abba"``, reversed on
  odd repetitions; every contender gets the same repetitions and the same inputs, so drift in
  the machine's load falls on all of them alike.
* **Two clocks.** ``time.perf_counter`` (wall) and ``time.process_time`` (CPU of this process,
  which other processes on a shared machine do not inflate) around each timed call.
* **One thread.** ``_pin`` sets the BLAS/OpenMP/numba thread variables before numpy loads;
  :func:`pin_threads` limits the pools already loaded (threadpoolctl) before timing.
* **Medians and IQR**, never the best of: ``median``, ``q25``, ``q75`` per clock.
* **Answers checked at every timed point.** ``compare(ours_answer, peer_answer)`` returns a
  difference for the same repetition; a peer whose largest difference exceeds ``tol`` (or is not
  finite, or that raised) gets ``status = "mismatch"`` (or ``"error"``) with ``max_diff`` and no
  ratio: it timed a different problem.
* **Warm and cold apart.** A contender's ``prepare(x)`` runs untimed before its timed
  ``run(prepared)``: a cold contender's prepare hands it fresh (copied) state, a warm one reuses
  its objects. Callers run warm and cold as separate :func:`interleave` calls and say what cold
  means for that benchmark.
"""

from __future__ import annotations

import gc
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import _pin  # noqa: F401  (first: thread variables before numpy)
import numpy as np


@dataclass
class Contender:
    """``run(prepare(x))`` is timed; ``prepare`` (untimed) defaults to passing ``x`` on."""

    name: str
    run: Callable[[Any], Any]
    prepare: Callable[[Any], Any] | None = None


_LIMITER = None


def pin_threads() -> list[dict]:
    """Limit every loaded BLAS/OpenMP pool to one thread; returns threadpoolctl's view."""
    global _LIMITER
    from threadpoolctl import threadpool_info, threadpool_limits
    _LIMITER = threadpool_limits(limits=1)
    return [{k: d.get(k) for k in ("user_api", "internal_api", "num_threads", "version")}
            for d in threadpool_info()]


def stats(values_s: Sequence[float]) -> dict:
    """Median and quartiles, in milliseconds, of times given in seconds."""
    a = np.asarray(values_s, float) * 1e3
    q25, med, q75 = np.percentile(a, [25, 50, 75])
    return {"median": float(med), "q25": float(q25), "q75": float(q75),
            "iqr": float(q75 - q25), "n": int(a.size)}


def order_for(rep: int, names: Sequence[str], order: str = "abab") -> list[str]:
    """The contenders' order in repetition ``rep``: always as given (``abab``), or reversed on
    odd repetitions (``abba``)."""
    if order not in ("abab", "abba"):
        raise ValueError(f"order must be 'abab' or 'abba', got {order!r}")
    names = list(names)
    return names[::-1] if order == "abba" and rep % 2 else names


def _finite_or_str(x: float) -> float | str:
    return float(x) if math.isfinite(x) else str(x)


def verdict(diffs: Sequence[float], tol: float, error: str | None = None) -> dict:
    """``status`` ok / mismatch / error with ``max_diff`` over every compared repetition."""
    if error is not None:
        out: dict = {"status": "error", "error": error}
        if len(diffs):
            out["max_diff"] = _finite_or_str(max(float(d) if math.isfinite(d) else math.inf
                                                 for d in diffs))
        return out
    clean_d = [float(d) if math.isfinite(float(d)) else math.inf for d in diffs]
    worst = max(clean_d, default=math.inf)
    out = {"status": "ok" if worst <= tol else "mismatch", "max_diff": _finite_or_str(worst)}
    if clean_d:
        out["worst_repetition"] = int(np.argmax(clean_d))
        out["repetitions_outside_tol"] = int(sum(d > tol for d in clean_d))
    return out


def interleave(contenders: Sequence[Contender], draw: Callable[[int], Any], *, reps: int,
               warmup: int = 2, ours: str = "ours",
               compare: Callable[[Any, Any], float] | dict[str, Callable] | None = None,
               tol: float = 0.0, order: str = "abab",
               wall: Callable[[], float] = time.perf_counter,
               cpu: Callable[[], float] = time.process_time) -> dict:
    """Time ``contenders`` interleaved over ``reps`` repetitions of inputs ``draw(rep)``.

    ``warmup`` repetitions run first (same order, untimed, answers unchecked; their inputs are
    ``draw(-1), draw(-2), ...``). ``compare`` (one function, or one per peer) gets ours' and
    the peer's answers of the same repetition. Returns ``{"contenders": {name: {"wall_ms",
    "cpu_ms"}}, "peers": {name: {"status", "max_diff", "ratio_wall", "ratio_cpu",
    "ratio_wall_paired"}}, "repetitions", "warmup", "order", "tolerance"}``; ratios are
    peer / ours (above 1: ours is faster) and are given only for ``status == "ok"``.
    """
    by_name = {c.name: c for c in contenders}
    if ours not in by_name:
        raise ValueError(f"no contender named {ours!r}")
    if len(by_name) != len(contenders):
        raise ValueError("contender names must be unique")
    names = [c.name for c in contenders]
    peers = [n for n in names if n != ours]
    threads = pin_threads()
    errors: dict[str, str] = {}
    t_wall: dict[str, list[float]] = {n: [] for n in names}
    t_cpu: dict[str, list[float]] = {n: [] for n in names}
    diffs: dict[str, list[float]] = {n: [] for n in peers}
    calls: list[tuple[int, str]] = []

    def one(name: str, x: Any, rep: int, timed: bool) -> Any:
        c = by_name[name]
        arg = c.prepare(x) if c.prepare is not None else x
        calls.append((rep, name))
        gc_was = gc.isenabled()
        gc.disable()
        try:
            c0, w0 = cpu(), wall()
            ans = c.run(arg)
            w1, c1 = wall(), cpu()
        finally:
            if gc_was:
                gc.enable()
        if timed:
            t_wall[name].append(w1 - w0)
            t_cpu[name].append(c1 - c0)
        return ans

    for rep in range(-warmup, reps):
        x = draw(rep)
        answers: dict[str, Any] = {}
        for name in order_for(rep, names, order):
            if name in errors:
                continue
            try:
                answers[name] = one(name, x, rep, rep >= 0)
            except Exception as exc:
                if name == ours:
                    raise
                errors[name] = f"{type(exc).__name__}: {exc}"[:300]
        if rep < 0 or compare is None:
            continue
        for name in peers:
            if name in answers:
                fn = compare[name] if isinstance(compare, dict) else compare
                diffs[name].append(float(fn(answers[ours], answers[name])))

    out: dict = {"repetitions": reps, "warmup": warmup, "order": order, "tolerance": tol,
                 "threads": threads, "contenders": {}, "peers": {}, "calls": len(calls)}
    for n in names:
        if t_wall[n]:
            out["contenders"][n] = {"wall_ms": stats(t_wall[n]), "cpu_ms": stats(t_cpu[n])}
    for n in peers:
        v = verdict(diffs[n], tol, errors.get(n)) if compare is not None else \
            ({"status": "error", "error": errors[n]} if n in errors else {"status": "unchecked"})
        if v["status"] == "ok" and len(t_wall[n]) == reps:
            mine, theirs = out["contenders"][ours], out["contenders"][n]
            v["ratio_wall"] = theirs["wall_ms"]["median"] / mine["wall_ms"]["median"]
            v["ratio_cpu"] = (theirs["cpu_ms"]["median"] / mine["cpu_ms"]["median"]
                              if mine["cpu_ms"]["median"] > 0 else None)
            v["ratio_wall_paired"] = float(np.median(np.asarray(t_wall[n])
                                                     / np.asarray(t_wall[ours])))
        out["peers"][n] = v
    out["_call_order"] = calls            # dropped by :func:`clean` before writing
    return out


def clean(result: dict) -> dict:
    """The result without its private entries (``_call_order``), for JSON."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def machine() -> dict:
    """What the numbers were measured on, including the thread pinning and the load."""
    import cvxpy
    import scipy
    info = {"python": platform.python_version(), "platform": platform.platform(),
            "cpu_count": os.cpu_count(), "numpy": np.__version__, "scipy": scipy.__version__,
            "cvxpy": cvxpy.__version__,
            "thread_env": {v: os.environ.get(v) for v in _pin.THREAD_VARS},
            "numpy_loaded_before_pin": _pin.NUMPY_LOADED_BEFORE_PIN,
            "threadpools": pin_threads()}
    if hasattr(os, "getloadavg"):
        info["loadavg_at_start"] = list(os.getloadavg())
    for mod in ("pandapower", "pypower", "lightsim2grid", "osqp", "clarabel", "numba"):
        try:
            m = __import__(mod)
            info[mod] = getattr(m, "__version__", "?")
        except ImportError:
            info[mod] = None
    return info


def summary(result: dict, ours: str = "ours") -> str:
    """One line per peer: its median vs ours, the ratios or why there is none."""
    lines = []
    me = result["contenders"][ours]
    for name, v in result["peers"].items():
        c = result["contenders"].get(name)
        t = f"{c['wall_ms']['median']:.3f} ms" if c else "-"
        if v["status"] == "ok":
            lines.append(f"  {name:28s} {t:>12s}  ours {me['wall_ms']['median']:.3f} ms  "
                         f"wall x{v['ratio_wall']:.2f}  cpu x{v['ratio_cpu'] or float('nan'):.2f}")
        else:
            lines.append(f"  {name:28s} {t:>12s}  {v['status']} "
                         f"(max_diff {v.get('max_diff')}) {v.get('error', '')}")
    return "\n".join(lines)
