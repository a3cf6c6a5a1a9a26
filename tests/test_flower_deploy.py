"""Real deployments on localhost (:class:`fedrl.flower.localhost.LocalDeployment`): a
SuperLink and four SuperNodes as subprocesses on free ports, the App bundle of
``deploy/flower`` submitted with ``flwr run``: plain, over TLS with authenticated SuperNodes,
with a SuperNode killed or one past the round's timeout, and with the server's machine
killed and the run resumed. Skipped where the ``flower`` extra is absent.

The plain deployment runs with the suite; the four drills (TLS with an intruder, a SuperNode
killed, one past the timeout, the server killed) start about forty processes and wait out
round timeouts on purpose, nine minutes on 2 cores: they are marked ``deployment`` and run on
their own, ``python -m pytest -q -m deployment`` (CI runs both)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("flwr")

from fedrl.flower.localhost import LocalDeployment  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MGS = ("mg_1", "mg_2", "mg_3", "mg_4")
TRAIN = "episodes = 1\nenvs = 1\n[env]\nk_steps = 8\n"      # tiny rounds


def _deploy(tmp_path: Path, calibration: dict, *, settings: str = "", rounds: int = 2,
            kill: str | None = None, tls: bool = False, drills: dict | None = None,
            intruder: bool = False, restart_server: bool = False) -> tuple[Path, dict]:
    """Train ``rounds`` rounds on a localhost deployment and return the run folder once the
    ServerApp has ended, with what was seen on the way (``before_kill``: the run folder's
    metrics and first checkpoint when the server was killed; ``dep``: the deployment, its
    processes ended, its logs and exit codes readable).

    ``kill`` names an MG whose SuperNode (and what it spawned) is killed as soon as round 0 is
    recorded; ``tls`` runs over TLS with every MG's key registered, and ``intruder`` adds a
    fifth SuperNode claiming to be mg_2 with a key nobody registered; ``drills`` maps an MG
    to node-configuration drills (the bundle then runs ``fedrl.flower.faults:drill_client``);
    ``restart_server`` kills the SuperLink with its ServerApp as soon as round 1's
    checkpoint is written, starts it again on the same port and database and submits the
    run again with ``resume=true``."""
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(calibration))
    train_cfg = tmp_path / "train.toml"
    train_cfg.write_text(f"rounds = {rounds}\n{TRAIN}")
    out = tmp_path / "run"
    config = (f"out='{out}' train-config='{train_cfg}' client-records='{tmp_path / 'nodes'}'"
              f" {settings}")
    seen: dict = {}
    with LocalDeployment(tmp_path / "deploy", ROOT / "deploy" / "flower", tls=tls,
                         clientapp="fedrl.flower.faults:drill_client" if drills else None
                         ) as dep:
        seen["dep"] = dep
        dep.start_superlink()
        for mg in MGS:
            dep.start_supernode(mg, {"mg": mg, "state-dir": str(tmp_path / "nodes" / mg),
                                     "calibration": str(cal), **(drills or {}).get(mg, {})})
        if intruder:
            dep.start_supernode("intruder", {"mg": "mg_2", "calibration": str(cal),
                                             "state-dir": str(tmp_path / "intruder")},
                                key=dep.node_key("intruder", register=False))
        dep.submit(config)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 900 and not dep.finished():
            rows = out / "metrics.jsonl"
            if kill is not None and kill in dep.procs and rows.exists() and rows.read_text():
                dep.kill(kill)                      # the machine of this MG dies
            first = out / "checkpoints" / "round_0001.pt"
            if restart_server and "before_kill" not in seen and first.exists():
                dep.kill_superlink()                # the server's machine dies
                seen["before_kill"] = {"metrics": rows.read_text(),
                                       "round_0001": first.read_bytes()}
                dep.start_superlink()
                dep.submit(config + " resume=true")
            if dep.procs["superlink"].poll() is not None:
                pytest.fail(f"the SuperLink exited\n{dep.tail()}")
            time.sleep(0.2)
        rows = out / "metrics.jsonl"
        if not (rows.exists() and len(rows.read_text().splitlines()) >= rounds):
            pytest.fail(f"{rounds} rounds did not finish\n{dep.tail()}")
        if tls:
            listed = dep.flwr(["supernode", "list", "local", "--format", "json"])
            seen["listed"] = listed.stdout
    return out, seen


def _rows(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


def _own_folder(tmp_path: Path, mg: str) -> Path:
    (run_dir,) = [d for d in (tmp_path / "nodes" / mg).iterdir() if d.is_dir()]
    return run_dir


def _checkpoint(out: Path, r: int) -> dict:
    import torch
    return torch.load(out / "checkpoints" / f"round_{r:04d}.pt", weights_only=False)


def test_a_localhost_deployment_of_four_supernodes_trains_two_rounds(tmp_path, calibration30):
    out, _ = _deploy(tmp_path, calibration30)
    rows = _rows(out)
    assert [r["round"] for r in rows] == [0, 1]
    for r in rows:
        agg = r["aggregation"]
        assert agg["clients"] == list(MGS)
        assert agg["n_rejected"] == agg["n_absent"] == 0 and "error" not in agg
        assert set(r["clients"]) == set(MGS)
    assert sorted(p.name for p in (out / "checkpoints").glob("round_*.pt")) == \
        ["round_0001.pt", "round_0002.pt"]
    assert json.loads((out / "config.json").read_text())["train"]["ties"] == "scheduled"
    for mg in MGS:                                  # each MG's state and model on its own disk
        run_dir = _own_folder(tmp_path, mg)
        assert (run_dir / "final.pt").exists()
        assert sorted(p.name for p in (run_dir / "states").iterdir()) == ["0001.pt", "0002.pt"]
        assert sorted(p.name for p in (run_dir / "rounds").iterdir()) == \
            ["0000.json", "0001.json"]


@pytest.mark.deployment
def test_tls_with_authenticated_supernodes_refuses_an_unregistered_key(tmp_path,
                                                                     calibration30):
    out, seen = _deploy(tmp_path, calibration30, rounds=1, tls=True, intruder=True)
    dep = seen["dep"]
    assert "Uvicorn running on https://127.0.0.1" in dep.log("superlink")     # TLS
    # the four registered keys are the run's four MGs: the server met exactly those nodes
    assert sorted(dep.node_ids) == list(MGS)
    nodes = _checkpoint(out, 1)["nodes"]
    assert {int(k): v for k, v in nodes.items()} == {dep.node_ids[mg]: mg for mg in MGS}
    (row,) = _rows(out)
    assert row["aggregation"]["clients"] == list(MGS) and row["aggregation"]["n_absent"] == 0
    # the SuperNode with an unregistered key was refused at activation: no node id, it
    # exited, and it never trained
    assert "Failed to activate SuperNode" in dep.log("intruder")
    assert "SuperNode ID" not in dep.log("intruder")
    assert dep.exited.get("intruder", 0) != 0
    assert "No SuperNode found with the given public key" in dep.log("superlink")
    assert not (tmp_path / "intruder").exists()
    listed = json.loads(seen["listed"][seen["listed"].index("{"):])
    # the SuperLink knows the four registered nodes only, all online
    assert sorted(int(n["node-id"]) for n in listed["nodes"]) == sorted(dep.node_ids.values())
    assert {n["status"] for n in listed["nodes"]} == {"online"}
    for mg in MGS:
        assert "SuperNode ID" in dep.log(mg)
        assert (_own_folder(tmp_path, mg) / "final.pt").exists()


@pytest.mark.deployment
def test_a_supernode_killed_mid_run_is_absent_and_the_round_completes(tmp_path,
                                                                     calibration30):
    out, _ = _deploy(tmp_path, calibration30, settings="min-clients=3 round-timeout=90.0",
                     kill="mg_4")
    rows = _rows(out)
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


@pytest.mark.deployment
def test_a_supernode_past_the_round_timeout_is_absent_and_the_round_completes(
        tmp_path, calibration30):
    # mg_3 answers 110 s after its round started, 10 s past the round's timeout whatever the
    # machine's load (then it takes the final encoder)
    out, _ = _deploy(tmp_path, calibration30, rounds=1,
                     settings="min-clients=3 round-timeout=100.0",
                     drills={"mg_3": {"drill": "slow", "drill-delay": "110"}})
    (row,) = _rows(out)
    agg = row["aggregation"]
    assert agg["clients"] == ["mg_1", "mg_2", "mg_4"] and "error" not in agg
    assert agg["absent"] == {"mg_3": "no reply within 100 s"} and agg["n_absent"] == 1
    assert agg["n_rejected"] == 0 and len(agg["weights"]) == 3
    assert set(row["clients"]) == {"mg_1", "mg_2", "mg_4"}
    # the encoder moved by the three uploads that arrived
    assert not np.array_equal(_checkpoint(out, 1)["global"],
                              _checkpoint_phi0(tmp_path, calibration30))
    for mg in ("mg_1", "mg_2", "mg_4"):
        assert (_own_folder(tmp_path, mg) / "rounds" / "0000.json").exists()


def _checkpoint_phi0(tmp_path: Path, calibration: dict) -> np.ndarray:
    """``Phi^0`` of the deployments' configuration."""
    from fedrl.train.config import TrainConfig
    from fedrl.train.loop import Trainer, initial_encoder
    cfg = TrainConfig.load(str(tmp_path / "train.toml"))
    cfg.ties = "scheduled"
    tr = Trainer(cfg, None, calibration=calibration)
    phi0 = initial_encoder(cfg, tr.obs_dim)
    tr.close()
    return phi0


@pytest.mark.deployment
def test_the_server_killed_mid_run_resumes_from_its_last_checkpoint(tmp_path, calibration30):
    from fedrl.train.config import TrainConfig
    from fedrl.train.loop import Trainer

    out, seen = _deploy(tmp_path, calibration30, rounds=2, restart_server=True)
    before = seen["before_kill"]
    assert [json.loads(x)["round"] for x in before["metrics"].splitlines()][:1] == [0]
    # every round exactly once, the rows from before the kill kept as they were
    rows = _rows(out)
    assert [r["round"] for r in rows] == [0, 1]
    assert (out / "metrics.jsonl").read_text().startswith(before["metrics"].splitlines()[0])
    assert all(r["aggregation"]["clients"] == list(MGS) for r in rows)
    # the resumed ServerApp started from round 1's checkpoint: it left that file as it was,
    # wrote the later ones and says so in config.json
    assert (out / "checkpoints" / "round_0001.pt").read_bytes() == before["round_0001"]
    assert sorted(p.name for p in (out / "checkpoints").glob("round_*.pt")) == \
        ["round_0001.pt", "round_0002.pt"]
    config = json.loads((out / "config.json").read_text())
    assert [r["rounds_done"] for r in config["resumes"]] == [1]
    run_uid = _checkpoint(out, 1)["run_uid"]
    assert _checkpoint(out, 2)["run_uid"] == run_uid and _checkpoint(out, 2)["rounds_done"] == 2
    for mg in MGS:                          # the MGs went on with the same run
        run_dir = _own_folder(tmp_path, mg)
        assert run_dir.name == run_uid and (run_dir / "final.pt").exists()
        assert sorted(p.name for p in (run_dir / "rounds").iterdir()) == \
            ["0000.json", "0001.json"]
    # the same encoder as two uninterrupted rounds of the in-process engine
    cfg = TrainConfig.load(str(tmp_path / "train.toml"))
    cfg.ties = "scheduled"
    ref = Trainer(cfg, None, calibration=calibration30)
    for r in range(2):
        ref.run_round(r)
    assert np.abs(_checkpoint(out, 2)["global"] - ref.global_vec).max() <= 1e-6
    ref.close()
