"""ROOT/all.json stays true when an invocation is killed, when two share a root, and when the
file is damaged (fedrl.studies.ledger)."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time

import pytest

import fedrl.studies.ledger as ledger_module
from fedrl.studies.ledger import SetLedger
from fedrl.studies.runs import RunStore

SETTINGS = {"presets": ["ieee30"], "seeds": 1}

# a child that puts an invocation on record, says so, and waits to be killed
CHILD = """
import sys, time
from fedrl.studies.ledger import SetLedger
from fedrl.studies.runs import RunStore
with SetLedger(RunStore(sys.argv[1]), {"presets": ["ieee30"], "seeds": 1}, jobs=1):
    print("on record", flush=True)
    time.sleep(600)
"""


def _log(root) -> list[dict]:
    (one_set,) = json.loads((root / "all.json").read_text())["sets"]
    return one_set["invocations"]


def _child(root, children: list) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(root)], stdout=subprocess.PIPE,
                            text=True)
    children.append(proc)
    ready, _, _ = select.select([proc.stdout], [], [], 120)
    assert ready and proc.stdout.readline().strip() == "on record"
    return proc


@pytest.mark.skipif(sys.platform == "win32", reason="flock is POSIX")
def test_a_killed_invocation_is_marked_and_a_live_one_is_not(tmp_path):
    """SIGKILL leaves no chance to write an outcome: the next writer sees the dead process's
    lock free and marks its entry; a live process's entry stays running."""
    children = []
    try:
        dead, live = _child(tmp_path, children), _child(tmp_path, children)
        dead.send_signal(signal.SIGKILL)
        dead.wait(timeout=30)
        with SetLedger(RunStore(tmp_path), SETTINGS, jobs=1) as mine:
            entries = {x["pid"]: x for x in _log(tmp_path)}
            assert entries[dead.pid]["outcome"].startswith(
                "ended unrecorded (killed, or the machine stopped) after its last record at ")
            assert entries[live.pid]["outcome"] == "running"
            assert entries[os.getpid()]["outcome"] == "running"
            assert not (tmp_path / "locks" / f"all.json.{entries[dead.pid]['id']}.alive"
                        ).exists()
            mine.save("finished")
    finally:
        for proc in children:
            proc.kill()
            proc.wait(timeout=30)
    assert [x["outcome"] for x in _log(tmp_path)][2] == "finished"


def test_two_invocations_on_one_root_keep_each_others_entries(tmp_path):
    """Each write merges into what is on disk: neither invocation's saves erase the other's
    entry or its phases, and the set's total is the sum of both."""
    store = RunStore(tmp_path)
    with SetLedger(store, SETTINGS, jobs=1) as a, SetLedger(store, SETTINGS, jobs=2) as b:
        a.record("train ieee30", time.perf_counter())
        b.record("islanding ieee30", time.perf_counter())
        a.save("finished")
        entries = _log(tmp_path)
        assert [x["id"] for x in entries] == [a.id, b.id]
        assert [x["outcome"] for x in entries] == ["finished", "running"]
        assert [[p["phase"] for p in x["phases"]] for x in entries] == [
            ["train ieee30"], ["islanding ieee30"]]
        b.save("finished")
    (one_set,) = json.loads((tmp_path / "all.json").read_text())["sets"]
    assert one_set["wall_s_total"] == pytest.approx(
        sum(x["wall_s"] for x in one_set["invocations"]), abs=0.11)
    # another set of settings gets its own entry list beside the first
    with SetLedger(store, {"presets": ["ieee118"]}, jobs=1) as c:
        c.save("finished")
    sets = json.loads((tmp_path / "all.json").read_text())["sets"]
    assert [len(x["invocations"]) for x in sets] == [2, 1]


def test_beat_rewrites_the_entry_at_most_once_a_minute(tmp_path, monkeypatch):
    store = RunStore(tmp_path)
    with SetLedger(store, SETTINGS, jobs=1) as mine:
        first = (tmp_path / "all.json").read_text()
        mine.beat()                                  # just written: nothing to do
        assert (tmp_path / "all.json").read_text() == first
        monkeypatch.setattr(ledger_module, "BEAT_S", 0.0)
        time.sleep(0.2)
        mine.beat()
        (entry,) = _log(tmp_path)
        assert entry["wall_s"] >= 0.2 and entry["outcome"] == "running"


@pytest.mark.parametrize("damaged", [b"{ half a log", b"\xff\xfe not UTF-8",
                                     b'{"sets": [{"invocations": {}}]}', b'[1, 2]'])
def test_an_unreadable_log_is_kept_aside_not_lost(tmp_path, damaged):
    (tmp_path / "all.json").write_bytes(damaged)
    messages = []
    with SetLedger(RunStore(tmp_path, notify=messages.append), SETTINGS, jobs=1):
        pass
    (aside,) = tmp_path.glob("all.json.unreadable-*")
    assert aside.read_bytes() == damaged
    assert len(_log(tmp_path)) == 1 and "not a log this version can read" in messages[0]


def test_an_entry_is_matched_by_what_reads_back(tmp_path):
    """Settings with tuples (lists once written) and a header that names an ``id`` still
    find this invocation's set and entry: one set, one entry, however many writes."""
    store = RunStore(tmp_path)
    with SetLedger(store, {"presets": ("ieee30",)}, jobs=1, id="not mine") as mine:
        mine.record("train ieee30", time.perf_counter())
        mine.save("finished")
    (entry,) = _log(tmp_path)
    assert entry["id"] == mine.id and entry["outcome"] == "finished"


def test_a_log_that_cannot_be_written_does_not_stop_the_work(tmp_path, monkeypatch):
    """beat() during training: a full disk is reported and the rounds go on; entering fails
    loudly and leaves no liveness lock behind."""
    messages = []
    store = RunStore(tmp_path, notify=messages.append)

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")
    with SetLedger(store, SETTINGS, jobs=1) as mine:
        monkeypatch.setattr(ledger_module, "atomic_write_text", disk_full)
        monkeypatch.setattr(ledger_module, "BEAT_S", 0.0)
        mine.beat()
        assert "No space left on device" in messages[-1]
    with pytest.raises(OSError, match="No space"), SetLedger(store, SETTINGS, jobs=1):
        pass
    assert not list((tmp_path / "locks").glob("all.json.*.alive"))


def test_older_entries_without_an_id_are_left_alone(tmp_path):
    """An entry of an older build has no lock to ask: it keeps its outcome."""
    old = {"sets": [{"settings": SETTINGS, "invocations": [
        {"started": "2026-12-24T09:55:19+00:00", "wall_s": 0.0, "outcome": "running"}]}]}
    (tmp_path / "all.json").write_text(json.dumps(old))
    with SetLedger(RunStore(tmp_path), SETTINGS, jobs=1) as mine:
        mine.save("finished")
    assert [x["outcome"] for x in _log(tmp_path)] == ["running", "finished"]
