"""A real deployment on localhost: a SuperLink and four SuperNodes as subprocesses (free ports,
``--insecure``), the App bundle of ``deploy/flower`` submitted with ``flwr run``, two rounds.
Skipped where the ``flower`` extra is absent."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("flwr")

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[0]} exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on {port}")


def _spawned(ports: list[int]) -> list[int]:
    """The Flower processes the SuperLink and SuperNodes spawned for this test (a ServerApp,
    ClientApps, SuperExecs in their own sessions): those whose command line names one of the
    test's own free ports."""
    marks = [f"127.0.0.1:{p}".encode() for p in ports]
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes()
        except OSError:
            continue
        if (b"flwr" in cmd or b"flower" in cmd) and any(m in cmd for m in marks):
            found.append(int(proc.name))
    return found


def _deploy(tmp_path: Path, calibration: dict, *, settings: str = "",
            kill: str | None = None) -> Path:
    """A SuperLink and four SuperNodes on free ports, two rounds submitted with ``flwr run``;
    ``kill`` names an MG whose SuperNode (and what it spawned) is killed as soon as round 0
    is recorded. Returns the run folder once the ServerApp has ended."""
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(calibration))
    train_cfg = tmp_path / "train.toml"
    train_cfg.write_text("rounds = 2\nepisodes = 1\nenvs = 1\n[env]\nk_steps = 8\n")
    out = tmp_path / "run"
    home = tmp_path / "flwr-home"
    home.mkdir()
    link = _free_port()
    (home / "config.toml").write_text(
        f'[superlink]\ndefault = "local-test"\n\n[superlink.local-test]\n'
        f'address = "127.0.0.1:{link}"\ninsecure = true\n')
    env = {**os.environ, "FLWR_TELEMETRY_ENABLED": "0", "FLWR_HOME": str(home),
           "OMP_NUM_THREADS": "1"}
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: dict[str, subprocess.Popen] = {}
    ports = {"superlink": link}

    def start(name: str, args: list[str]) -> subprocess.Popen:
        log = open(logs / f"{name}.log", "w")      # noqa: SIM115 (closed with the process)
        p = subprocess.Popen([str(BIN / args[0]), *args[1:]], env=env, cwd=tmp_path,
                             stdout=log, stderr=subprocess.STDOUT)
        procs[name] = p
        return p

    def ended() -> bool:
        return "Finished task" in (logs / "superlink.log").read_text()

    try:
        superlink = start("superlink", ["flower-superlink", "--insecure", "--host",
                                        "127.0.0.1", "--port", str(link),
                                        "--database", str(tmp_path / "state.db"),
                                        "--disable-runtime-dependency-installation"])
        _wait_port(link, superlink)
        for i in range(4):
            mg = f"mg_{i + 1}"
            state = tmp_path / "nodes" / mg
            ports[mg] = _free_port()
            start(mg, ["flower-supernode", "--insecure", "--superlink", f"127.0.0.1:{link}",
                       "--host", "127.0.0.1", "--port", str(ports[mg]),
                       "--node-config", f"mg='{mg}' state-dir='{state}' calibration='{cal}'"])
        app = tmp_path / "app"
        shutil.copytree(ROOT / "deploy" / "flower", app)
        submit = subprocess.run(
            [str(BIN / "flwr"), "run", str(app), "local-test", "--run-config",
             f"out='{out}' train-config='{train_cfg}' client-records='{tmp_path / 'nodes'}'"
             f" {settings}"],
            env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert submit.returncode == 0, submit.stdout + submit.stderr
        t0 = time.monotonic()
        while time.monotonic() - t0 < 600 and not ended():
            rows = out / "metrics.jsonl"
            if kill is not None and kill in procs and rows.exists() and rows.read_text():
                victim = procs.pop(kill)            # the machine of this MG dies
                victim.kill()
                victim.wait()
                for pid in _spawned([ports[kill]]):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, 9)
            if superlink.poll() is not None:
                pytest.fail("the SuperLink exited")
            time.sleep(0.2)
        rows = out / "metrics.jsonl"
        if not (rows.exists() and len(rows.read_text().splitlines()) >= 2):
            text = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                             for p in sorted(logs.glob("*.log")))
            pytest.fail(f"two rounds did not finish\n{text}")
    finally:
        for p in procs.values():              # only the processes this test started
            p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for pid in _spawned(list(ports.values())):    # what Flower spawned and left behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)
    return out


def _own_folder(tmp_path: Path, mg: str) -> Path:
    (run_dir,) = [d for d in (tmp_path / "nodes" / mg).iterdir() if d.is_dir()]
    return run_dir


def test_a_localhost_deployment_of_four_supernodes_trains_two_rounds(tmp_path, calibration30):
    out = _deploy(tmp_path, calibration30)
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1]
    for r in rows:
        agg = r["aggregation"]
        assert agg["clients"] == ["mg_1", "mg_2", "mg_3", "mg_4"]
        assert agg["n_rejected"] == agg["n_absent"] == 0 and "error" not in agg
        assert set(r["clients"]) == {"mg_1", "mg_2", "mg_3", "mg_4"}
    assert sorted(p.name for p in (out / "checkpoints").glob("round_*.pt")) == \
        ["round_0001.pt", "round_0002.pt"]
    assert json.loads((out / "config.json").read_text())["train"]["ties"] == "scheduled"
    for mg in ("mg_1", "mg_2", "mg_3", "mg_4"):   # each MG's state and model on its own disk
        run_dir = _own_folder(tmp_path, mg)
        assert (run_dir / "final.pt").exists()
        assert sorted(p.name for p in (run_dir / "states").iterdir()) == ["0001.pt", "0002.pt"]
        assert sorted(p.name for p in (run_dir / "rounds").iterdir()) == \
            ["0000.json", "0001.json"]


def test_a_supernode_killed_mid_run_is_absent_and_the_round_completes(tmp_path,
                                                                     calibration30):
    out = _deploy(tmp_path, calibration30, settings="min-clients=3 round-timeout=45.0",
                  kill="mg_4")
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1]
    assert rows[0]["aggregation"]["n_absent"] == 0
    second = rows[1]["aggregation"]
    assert second["clients"] == ["mg_1", "mg_2", "mg_3"] and "error" not in second
    assert list(second["absent"]) == ["mg_4"] and second["n_absent"] == 1
    assert sorted(p.name for p in (out / "checkpoints").glob("round_*.pt")) == \
        ["round_0001.pt", "round_0002.pt"]
    for mg in ("mg_1", "mg_2", "mg_3"):
        assert (_own_folder(tmp_path, mg) / "final.pt").exists()
    assert not (_own_folder(tmp_path, "mg_4") / "rounds" / "0001.json").exists()
