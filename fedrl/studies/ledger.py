"""``ROOT/all.json``: the log of ``brfed study all``, one entry per set of settings, each with
every invocation that worked on it (when it started, what it did, how long each part took and
how it ended).

The log has to stay true when an invocation does not end by itself, and when two share a root:

- every write re-reads the file under the store's lock and merges this invocation's entry
  (found by its ``id``) into what is there, so a second invocation on the same root never
  overwrites the first one's entries with an old copy;
- the entry is rewritten at least once a minute while training (:meth:`SetLedger.beat`), so a
  killed invocation keeps its wall time up to its last minute;
- each invocation holds an exclusive ``flock`` on a lock file of its own while it runs. The
  system releases it when the process dies, even on ``SIGKILL`` or a power cut, so the next
  writer tells a live ``"running"`` entry from a dead one and marks the dead one
  ``"ended unrecorded ..."`` instead of leaving it ``"running"`` for ever. Entries written by
  builds older than this (no ``id``) are left as they are: nothing tells whether they live.
"""

from __future__ import annotations

import json
import os
import socket
import time
from datetime import datetime, timezone
from pathlib import Path

from fedrl.studies.runs import RunStore
from fedrl.train.runfolder import atomic_write_text

BEAT_S = 60.0                                # the longest a running entry goes unwritten


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _lock_free(lock: Path) -> bool:
    """Whether nobody holds ``lock`` (a missing file is free). Without ``fcntl`` nothing can
    tell, and the holder is taken to be alive."""
    try:
        import fcntl
    except ImportError:                  # pragma: no cover - not on POSIX
        return False
    if not lock.exists():
        return True
    with open(lock, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(fh, fcntl.LOCK_UN)
    return True


class SetLedger:
    """This invocation's entry in ``ROOT/all.json`` (see the module doc).

    Use it as a context manager: entering takes the liveness lock and puts the entry on record
    as ``"running"``; :meth:`record` adds a finished part, :meth:`beat` refreshes the wall
    time, :meth:`save` with an outcome ends the entry; leaving releases the lock.
    """

    def __init__(self, store: RunStore, settings: dict, **header) -> None:
        self.store = store
        self.path = store.root / "all.json"
        self.settings = settings
        self.host = socket.gethostname()
        self.id = f"{self.host}-{os.getpid()}-{time.time_ns()}"
        self.entry = {"id": self.id, "host": self.host, "pid": os.getpid(),
                      "started": _now(), **header, "phases": [], "wall_s": 0.0,
                      "outcome": "running"}
        self._t0 = time.perf_counter()
        self._saved = self._t0
        self._alive = None                   # the open file holding the liveness lock

    def _lock_of(self, run_id: str) -> Path:
        return self.store.root / "locks" / f"all.json.{run_id}.alive"

    def __enter__(self) -> SetLedger:
        try:
            import fcntl
        except ImportError:                  # pragma: no cover - not on POSIX
            fcntl = None
        lock = self._lock_of(self.id)
        lock.parent.mkdir(parents=True, exist_ok=True)
        self._alive = open(lock, "a")
        if fcntl is not None:
            fcntl.flock(self._alive, fcntl.LOCK_EX)
        self.save()
        return self

    def __exit__(self, *exc) -> None:
        if self._alive is not None:
            self._alive.close()              # closing releases the flock
            self._alive = None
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
        """Rewrite the entry if it is older than :data:`BEAT_S` (called as rounds finish)."""
        if time.perf_counter() - self._saved >= BEAT_S:
            self.save()

    def save(self, outcome: str | None = None) -> None:
        """Merge this entry (with ``outcome`` if given) into the file, under the store's lock."""
        self.entry["wall_s"] = self.wall_s
        self.entry["updated"] = _now()
        if outcome is not None:
            self.entry["outcome"] = outcome
        with self.store.locked(self.path):
            ledger = self._read()
            self._close_dead(ledger)
            mine = next((x for x in ledger["sets"] if isinstance(x, dict)
                         and x.get("settings") == self.settings), None)
            if mine is None:
                mine = {"settings": self.settings, "invocations": []}
                ledger["sets"].append(mine)
            runs = mine.setdefault("invocations", [])
            at = next((i for i, x in enumerate(runs) if isinstance(x, dict)
                       and x.get("id") == self.id), None)
            if at is None:
                runs.append(self.entry)
            else:
                runs[at] = self.entry
            mine["wall_s_total"] = round(sum(float(x.get("wall_s", 0.0)) for x in runs
                                             if isinstance(x, dict)), 1)
            atomic_write_text(self.path, json.dumps(ledger, indent=2) + "\n")
        self._saved = time.perf_counter()

    def _read(self) -> dict:
        """The log on disk; a log in the first release's one-set layout becomes a set of its
        own; an unreadable file is kept aside as ``all.json.unreadable-<time>``, not lost."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {"sets": []}
        try:
            earlier = json.loads(text)
        except ValueError:
            earlier = None
        if isinstance(earlier, dict) and isinstance(earlier.get("sets"), list):
            return earlier
        if isinstance(earlier, dict) and "invocations" in earlier:     # one set's log (fccc73a)
            return {"sets": [earlier]}
        aside = self.path.with_name(f"all.json.unreadable-{time.strftime('%Y%m%dT%H%M%S')}")
        os.replace(self.path, aside)
        if self.store.notify is not None:
            self.store.notify(f"{self.path} could not be read; kept as {aside}, a new log "
                              "begins")
        return {"sets": []}

    def _close_dead(self, ledger: dict) -> None:
        """Mark the ``"running"`` entries of this host whose process is gone."""
        for one_set in ledger["sets"]:
            for x in one_set.get("invocations", []) if isinstance(one_set, dict) else []:
                if not (isinstance(x, dict) and x.get("outcome") == "running"
                        and isinstance(x.get("id"), str) and x["id"] != self.id
                        and x.get("host") == self.host):
                    continue
                lock = self._lock_of(x["id"])
                if _lock_free(lock):
                    x["outcome"] = ("ended unrecorded (killed, or the machine stopped) after "
                                    f"its last record at {x.get('updated', x.get('started'))}")
                    lock.unlink(missing_ok=True)
