"""The Flower engine: parity with the in-process engine, what leaves a client, faults.

Each test that runs Flower starts its simulation engine (Ray) once, on tiny rounds (one
episode of 8 steps). Skipped where the ``flower`` extra is absent."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from fedrl.train.config import TrainConfig
from fedrl.train.loop import Trainer, initial_encoder
from fedrl.train.runfolder import RunFolder
from fedrl.train.server import tie_schedule

K = 8


def _cfg(**kw) -> TrainConfig:
    return TrainConfig(episodes=1, envs=1, ties="scheduled", env={"k_steps": K}, **kw)


def _keys(d: dict, prefix: str = "") -> set[str]:
    """Every key path of a metrics row (the contents of the MG-keyed maps excluded)."""
    out = set()
    for k, v in d.items():
        out.add(prefix + k)
        if isinstance(v, dict) and k not in ("rejected", "absent"):
            out |= _keys(v, f"{prefix}{k}.")
    return out


def _summary(content) -> dict:
    """What a reply holds: every record by kind, name and key, arrays by dtype and shape."""
    return {"arrays": {n: {k: (str(a.numpy().dtype), a.numpy().shape) for k, a in rec.items()}
                       for n, rec in content.array_records.items()},
            "metrics": {n: sorted(rec) for n, rec in content.metric_records.items()},
            "configs": {n: sorted(rec) for n, rec in content.config_records.items()}}


def test_flower_matches_the_in_process_engine_resumes_and_sends_only_the_encoder(
        tmp_path, calibration30):
    pytest.importorskip("flwr")
    from fedrl.flower import protocol
    from fedrl.flower.simulation import train_flower

    cfg = _cfg(rounds=2)
    run = RunFolder(tmp_path / "flower")
    run.check_fresh()
    received: list[tuple[str, dict, bytes]] = []

    def tap(mg, content):
        received.append((mg, _summary(content), protocol.read_upload(content)[0].tobytes()))
    rows, phi = train_flower(cfg, run, calibration=calibration30, tap=tap)

    ref_run = RunFolder(tmp_path / "inprocess")
    ref_run.check_fresh()
    ref = Trainer(cfg, ref_run, calibration=calibration30)
    assert np.array_equal(initial_encoder(cfg, ref.obs_dim), ref.global_vec)
    ref_rows = [ref.run_round(0)]
    after_1 = ref.global_vec.copy()
    ref_rows.append(ref.run_round(1))
    ref.run.save_final(ref.final_state())

    # the aggregated encoder after round 1 (the server's checkpoint) and after round 2
    ckpt = torch.load(run.checkpoints / "round_0001.pt", weights_only=False)
    assert ckpt["rounds_done"] == 1 and ckpt["engine"] == "flower"
    assert np.abs(ckpt["global"] - after_1).max() <= 1e-6
    assert not np.array_equal(after_1, initial_encoder(cfg, ref.obs_dim))
    assert np.abs(phi - ref.global_vec).max() <= 1e-6
    # the same run folder: metrics rows of the same keys and numbers, checkpoints, final model
    disk = run.read_metrics()
    assert [r["round"] for r in disk] == [0, 1] == [r["round"] for r in rows]
    for got, want in zip(disk, ref_rows):
        assert _keys(got) == _keys(json.loads(json.dumps(want)))
        assert got["aggregation"]["weights"] == pytest.approx(want["aggregation"]["weights"],
                                                              abs=1e-9)
        assert got["mean_reward"] == pytest.approx(want["mean_reward"], abs=1e-9)
        assert got["aggregation"]["n_rejected"] == got["aggregation"]["n_absent"] == 0
    assert sorted(p.name for p in run.checkpoints.glob("round_*.pt")) == \
        ["round_0001.pt", "round_0002.pt"]
    final, want = run.load_final(), ref_run.load_final()
    assert set(final) == set(want) and final["agents"] == want["agents"]
    for a, b in zip(final["models"], want["models"]):
        for k in b:
            assert torch.allclose(a[k], b[k], atol=1e-6), k
    for mg in cfg.client_names():               # each MG's own state stays in its folder
        states = run.root / "clients" / mg / ckpt["run_uid"] / "states"
        assert sorted(p.name for p in states.iterdir()) == ["0001.pt", "0002.pt"]

    # stopped after round 1 and resumed from the server's checkpoint: the same run
    stopped = RunFolder(tmp_path / "resumed")
    stopped.check_fresh()
    first, _ = train_flower(cfg, stopped, calibration=calibration30, rounds=1)
    assert len(first) == 1 and not (stopped.final / "model.pt").exists()
    rest, phi_resumed = train_flower(cfg, stopped, calibration=calibration30, resume=True)
    assert [r["round"] for r in rest] == [1]
    assert np.abs(phi_resumed - ref.global_vec).max() <= 1e-6
    assert [r["round"] for r in stopped.read_metrics()] == [0, 1]
    assert stopped.read_metrics()[1]["aggregation"]["weights"] == \
        pytest.approx(disk[1]["aggregation"]["weights"], abs=1e-9)
    assert (stopped.final / "model.pt").exists()

    # on the wire: per round and MG one float32 encoder update and the three claims, nothing
    # else, of the same size whatever the MG's devices (their action sizes differ)
    assert len({len(lo) for lo, _ in final["bounds"].values()}) > 1
    d = ref.global_vec.size
    assert sorted(mg for mg, _, _ in received) == sorted(cfg.client_names() * 2)
    for mg, summary, raw in received:
        assert summary == {"arrays": {"update": {"encoder": ("float32", (d,))}},
                           "metrics": {"report": ["n_samples", "quality", "reward"]},
                           "configs": {}}, mg
        assert len(raw) == 4 * d
    ref.close()


def test_malformed_and_failed_uploads_are_counted_and_the_round_completes(tmp_path,
                                                                          calibration30):
    pytest.importorskip("flwr")
    from fedrl.flower.faults import UploadFault
    from fedrl.flower.simulation import train_flower

    cfg = _cfg(rounds=1, aggregator="fedavg")
    faults = UploadFault({"mg_2": "nan", "mg_3": "shape", "mg_4": "raise"})
    rows, phi = train_flower(cfg, None, calibration=calibration30,
                             state_root=tmp_path / "nodes", mods=[faults], min_clients=3)
    agg = rows[0]["aggregation"]
    assert agg["clients"] == ["mg_1", "mg_2", "mg_3"]
    assert agg["n_rejected"] == 2 and set(agg["rejected"]) == {"1", "2"}
    assert "non-finite" in agg["rejected"]["1"] and "shape" in agg["rejected"]["2"]
    assert agg["n_absent"] == 1 and list(agg["absent"]) == ["mg_4"]
    assert agg["weights"][1] == agg["weights"][2] == 0.0 and "error" not in agg
    # the encoder moved by mg_1's upload alone, the one the in-process mg_1 makes
    whole = Trainer(cfg, None, calibration=calibration30)
    phi0 = whole.global_vec.copy()
    mg1 = whole.local_round(0, phi0, tie_schedule(cfg, 0)).uploads[0]
    assert np.abs(phi - (phi0.astype(np.float64) + mg1.update)).max() <= 1e-6
    whole.close()
    with pytest.raises(ValueError, match="unknown faults"):
        UploadFault({"mg_1": "slow"})


def test_brfed_train_engine_flower_writes_the_run_folder(tmp_path, capsys):
    pytest.importorskip("flwr")
    from fedrl.cli import main

    cfg_file = tmp_path / "small.toml"
    cfg_file.write_text(f'rounds = 1\nepisodes = 1\n[env]\nwarmup_steps = 30\nk_steps = {K}\n')
    out = tmp_path / "run"
    code = main(["train", "--engine", "flower", "--config", str(cfg_file), "--out", str(out),
                 "--eval-episodes", "1", "--quiet", "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    for f in ("config.json", "calibration.json", "metrics.jsonl", "metrics.csv", "curves.png",
              "final/model.pt", "evaluation.json", "checkpoints/round_0001.pt"):
        assert (out / f).exists(), f
    assert json.loads((out / "config.json").read_text())["train"]["ties"] == "scheduled"
    report = json.loads(captured.out.strip().splitlines()[-1])
    assert report["rounds"] == 1 and set(report["metrics"]["clients"]) == \
        {"mg_1", "mg_2", "mg_3", "mg_4"}
    assert main(["train", "--resume", str(out), "--quiet"]) == 2       # the in-process engine
    assert "--engine flower" in capsys.readouterr().err
    assert main(["train", "--engine", "flower", "--ties", "coupled", "--rounds", "1",
                 "--out", str(tmp_path / "other")]) == 2
    assert "--ties scheduled" in capsys.readouterr().err


def test_the_core_runs_without_flower():
    """With ``flwr`` unimportable the package and the in-process engine still import, and
    ``--engine flower`` says which extra to install."""
    code = ("import sys; sys.modules['flwr'] = None; sys.modules['ray'] = None\n"
            "import fedrl.cli, fedrl.train.loop, fedrl.train.server, fedrl.studies\n"
            "from fedrl.cli import main\n"
            "sys.exit(main(['train', '--engine', 'flower', '--rounds', '1']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "FLWR_TELEMETRY_ENABLED": "0"})
    assert proc.returncode == 2, proc.stderr
    assert "brfedmappo[flower]" in proc.stderr and "Python >= 3.11" in proc.stderr
