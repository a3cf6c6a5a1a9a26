"""``ROOT/all.json``: the log of ``brfed study all``, one entry per set of settings, each with
every invocation that worked on it (when it started, what it did, how long each part took and
how it ended).

The log has to stay true when an invocation does not end by itself, and when two share a root
(POSIX; without ``fcntl``, on Windows, the log is written unlocked and dead entries stay
``"running"``):

- every write re-reads the file under the store's lock and merges this invocation's entry
  (found by its ``id``) into what is there, so a second invocation on the same root never
  overwrites the first one's entries with an old copy. (An invocation of a build older than
  this module still writes its whole in-memory copy back, unlocked.)
- the entry is rewritten as rounds finish, at most once a minute (:meth:`SetLedger.beat`), so
  a killed invocation keeps its wall time up to its last rounds;
- each invocation holds an exclusive ``flock`` on a lock file of its own while it runs. The
  system releases it when the process dies, even on ``SIGKILL`` or a power cut, so the next
  writer tells a live ``"running"`` entry from a dead one and marks the dead one
  ``"ended unrecorded ..."`` instead of leaving it ``"running"`` for ever. A live entry that a
  writer on another host misjudged (a file system whose locks do not cross hosts) is put back
  by its owner's next write, which replaces the entry by its id. Entries of builds older than
  this module (no ``id``) are left as they are: nothing tells whether they live.
- a write is not cut in half by Ctrl-C or SIGTERM: both are held back until it is done.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import time
import uuid
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path

from fedrl.studies.runs import RunStore, exclusive
from fedrl.train.runfolder import atomic_write_text

BEAT_S = 60.0                                # a running entry is rewritten at most this often


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _lock_free(lock: Path) -> bool:
    """Whether nobody holds ``lock`` (a missing file is free). Without ``fcntl`` nothing can
    tell, and the holder is taken to be alive."""
    try:
        import fcntl
    except ImportError:                  # pragma: no cover - not on POSIX
        return False
    try:
        with open(lock) as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            fcntl.flock(fh, fcntl.LOCK_UN)
    except FileNotFoundError:
        return True
    return True


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Ctrl-C and SIGTERM delivered after the block instead of inside it (POSIX)."""
    if not hasattr(signal, "pthread_sigmask"):       # pragma: no cover - not on POSIX
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _well_formed(log) -> bool:
    """The layout this module writes: ``{"sets": [{"settings", "invocations": [...]}]}``."""
    return (isinstance(log, dict) and isinstance(log.get("sets"), list)
            and all(isinstance(x, dict) and isinstance(x.get("invocations", []), list)
                    and all(isinstance(i, dict) for i in x.get("invocations", []))
                    for x in log["sets"]))


def _running_entries(log: dict) -> Iterator[dict]:
    for one_set in log["sets"]:
        for entry in one_set.get("invocations", []):
            if entry.get("outcome") == "running" and isinstance(entry.get("id"), str):
                yield entry


def _seconds(entry: dict) -> float:
    wall = entry.get("wall_s")
    return float(wall) if isinstance(wall, (int, float)) else 0.0


class SetLedger:
    """This invocation's entry in ``ROOT/all.json`` (see the module doc).

    Use it as a context manager: entering takes the liveness lock and puts the entry on record
    as ``"running"``; :meth:`record` adds a finished part, :meth:`beat` refreshes the wall
    time, :meth:`save` with an outcome ends the entry; leaving releases the lock.
    ``header``: what the entry says of the invocation (jobs, runs to train, ...).
    """

    def __init__(self, store: RunStore, settings: dict, **header) -> None:
        self.store = store
        self.path = store.root / "all.json"
        self.settings = json.loads(json.dumps(settings))   # as it reads back (tuples: lists)
        self.id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:12]}"
        self.entry = {**header, "id": self.id, "host": socket.gethostname(),
                      "pid": os.getpid(), "started": _now(), "phases": [], "wall_s": 0.0,
                      "outcome": "running"}
        self._t0 = time.perf_counter()
        self._saved = self._t0
        self._alive = None                   # holds the liveness lock while entered

    def _lock_of(self, run_id: str) -> Path:
        return self.store.root / "locks" / f"all.json.{run_id}.alive"

    def __enter__(self) -> SetLedger:
        self._alive = contextlib.ExitStack()
        self._alive.enter_context(exclusive(self._lock_of(self.id)))
        try:
            self.save()
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self._alive is not None:
            self._alive.close()              # releases the flock
            self._alive = None
            with contextlib.suppress(OSError):
                self._lock_of(self.id).unlink(missing_ok=True)

    @property
    def wall_s(self) -> float:
        return round(time.perf_counter() - self._t0, 1)

    def record(self, phase: str, t0: float, folder: str | None = None) -> None:
        """A part of the set finished: its name, output folder and wall time since ``t0``."""
        self.entry["phases"].append({"phase": phase, "folder": folder,
                                     "wall_s": round(time.perf_counter() - t0, 1)})
        self.save()

    def beat(self) -> None:
        """Rewrite the entry if it is older than :data:`BEAT_S` (called as rounds finish). A
        log that cannot be written (a full disk) is reported, and the training goes on."""
        if time.perf_counter() - self._saved < BEAT_S:
            return
        try:
            self.save()
        except OSError as exc:
            self._saved = time.perf_counter()          # try again a minute later
            if self.store.notify is not None:
                self.store.notify(f"could not update {self.path}: {exc}")

    def save(self, outcome: str | None = None) -> None:
        """Merge this entry (with ``outcome`` if given) into the file, under the store's lock,
        with Ctrl-C and SIGTERM held back until it is written."""
        self.entry["wall_s"] = self.wall_s
        self.entry["updated"] = _now()
        if outcome is not None:
            self.entry["outcome"] = outcome
        with _signals_held(), self.store.locked(self.path):
            log = self._read()
            self._close_dead(log)
            mine = next((x for x in log["sets"] if x.get("settings") == self.settings), None)
            if mine is None:
                mine = {"settings": self.settings, "invocations": []}
                log["sets"].append(mine)
            runs = mine.setdefault("invocations", [])
            at = next((i for i, x in enumerate(runs) if x.get("id") == self.id), None)
            if at is None:
                runs.append(self.entry)
            else:
                runs[at] = self.entry
            mine["wall_s_total"] = round(sum(_seconds(x) for x in runs), 1)
            atomic_write_text(self.path, json.dumps(log, indent=2) + "\n")
        self._saved = time.perf_counter()

    def _read(self) -> dict:
        """The log on disk; a log in the first release's one-set layout becomes a set of its
        own; a file that is not such a log is kept aside as ``all.json.unreadable-<UTC time>``,
        not lost."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return {"sets": []}
        try:
            earlier = json.loads(data.decode("utf-8"))
        except ValueError:                   # not UTF-8, or not JSON
            earlier = None
        if isinstance(earlier, dict) and "sets" not in earlier and "invocations" in earlier:
            earlier = {"sets": [earlier]}                 # one set's log (fccc73a)
        if _well_formed(earlier):
            return earlier
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
        aside = self.path.with_name(f"all.json.unreadable-{stamp}")
        os.replace(self.path, aside)
        if self.store.notify is not None:
            self.store.notify(f"{self.path} is not a log this version can read; kept as "
                              f"{aside}, a new log begins")
        return {"sets": []}

    def _close_dead(self, log: dict) -> None:
        """Mark the ``"running"`` entries whose process holds its liveness lock no more."""
        for entry in _running_entries(log):
            if entry["id"] == self.id:
                continue
            lock = self._lock_of(entry["id"])
            if _lock_free(lock):
                entry["outcome"] = ("ended unrecorded (killed, or the machine stopped) after "
                                    "its last record at "
                                    f"{entry.get('updated', entry.get('started'))}")
                with contextlib.suppress(OSError):
                    lock.unlink(missing_ok=True)
