"""The paper's studies at toy size: runs are trained once and shared, tables carry the paper's
numbers beside ours, a finished run is reused, a run of another configuration is refused."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

from fedrl.studies.paper import PAPER, Settings, plan, run_study
from fedrl.studies.runs import RunStore, _hash
from fedrl.train.config import TrainConfig
from fedrl.train.runfolder import RunFolderError
from fedrl.train.server import TIMING

TINY = Settings(presets=("ieee30",), seeds=1, rounds=1, episodes=1, transfer_rounds=0,
                env={"k_steps": 8})


@pytest.fixture
def store(tmp_path, calibration30) -> RunStore:
    """A store whose calibration cache already holds the suite's ieee30 seed-0 calibration
    (calibrating is what a study's first run would otherwise spend its time on)."""
    path = tmp_path / "calibrations" / f"ieee30-s0-{_hash(TINY.env)}.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(calibration30))
    return RunStore(tmp_path)


def _runs(store: RunStore) -> list[str]:
    return sorted(p.name for p in (store.root / "runs").iterdir())


def test_fl_vs_local_then_islanding_reuse_the_runs(store, tmp_path):
    out = tmp_path / "out"
    payload = run_study("fl-vs-local", store, TINY, out)
    res = payload["result"]["ieee30"]
    for mode in ("local", "fl"):
        m, sd = res[mode]["burst_recall"]
        assert 0.0 <= m <= 1.0 and sd == 0.0            # one seed: no spread
        assert np.isfinite(res[mode]["mean_reward"][0])
    assert set(res["baselines"]) == {"zero", "max_mtd", "eta_rule", "random"}
    # each [mean, std] comes with the per-seed values it was taken over, in result.json too
    written = json.loads((out / "fl-vs-local" / "result.json").read_text())
    samples = written["samples"]["ieee30"]
    for mode in ("local", "fl"):
        assert set(samples[mode]) == set(res[mode]) - {"transfer_drop_pp"}   # no transfer
        for key in samples[mode]:
            m = written["result"]["ieee30"][mode][key][0]
            seeds = [x for x in samples[mode][key] if x is not None and np.isfinite(x)]
            assert len(samples[mode][key]) == TINY.seeds
            assert (np.isnan(m) and not seeds) or m == pytest.approx(np.mean(seeds)), key
    runs = _runs(store)
    assert len(runs) == 2 and {r.split("-")[1] for r in runs} == {"local", "fl"}
    md = (out / "fl-vs-local").glob("*.md")
    text = "".join(p.read_text() for p in md)
    assert f"[{PAPER['flnofl']['ieee30']['recall_pct'][1]}]" in text   # paper beside ours
    assert json.loads((out / "fl-vs-local" / "result.json").read_text())["study"] == \
        "fl-vs-local"
    # islanding and detection stand on the same FL / Non-FL runs: nothing new is trained
    stamp = {r: (store.root / "runs" / r / "final" / "model.pt").stat().st_mtime_ns
             for r in runs}
    run_study("islanding", store, TINY, out)
    t0 = time.perf_counter()
    payload = run_study("detection", store, TINY, out, started=t0 - 1000.0)
    # a study whose runs were trained before run_study (--jobs) counts from its start
    assert 1000.0 <= payload["wall_s"] < 1000.0 + (time.perf_counter() - t0) + 1e-6
    assert _runs(store) == runs
    assert stamp == {r: (store.root / "runs" / r / "final" / "model.pt").stat().st_mtime_ns
                     for r in runs}


def test_store_refuses_a_folder_of_another_configuration(store):
    cfg = TINY.config("ieee30", 0, mode="local")
    folder = store.folder(cfg)
    folder.root.mkdir(parents=True)
    other = TrainConfig.from_dict({**cfg.to_dict(), "rounds": 7})
    folder.write_config(other.to_dict(), {"study": True})
    with pytest.raises(RunFolderError, match="another configuration"):
        store.run(cfg)


def test_plan_lists_each_run_once():
    s = Settings(presets=("ieee30", "ieee118"), seeds=2, rounds=3)
    runs = plan("fl-vs-local", s)
    assert len(runs) == 2 * 2 * 2                       # presets x modes x seeds
    assert len({c.key() for c in runs}) == len(runs)
    assert len(plan("islanding", s)) == len(runs)       # the same runs, not new ones
    with pytest.raises(ValueError, match="unknown study"):
        run_study("nope", RunStore("/nonexistent"), s, "/nonexistent")


def test_study_cli_dry_run(capsys):
    from fedrl.cli import main
    assert main(["study", "aggregation", "--presets", "ieee30", "--seeds", "2",
                 "--rounds", "3", "--dry-run"]) == 0
    out = capsys.readouterr().out
    for rule in ("fedavg", "median", "trimmed_mean", "krum", "reward_weighted"):
        assert rule in out


def test_smoothing_is_a_trailing_mean():
    from fedrl.studies.paper import _smooth
    c = np.random.default_rng(0).normal(size=(12, 3))
    got = _smooth(c, 4)
    for t in range(12):
        np.testing.assert_allclose(got[t], c[max(0, t - 3):t + 1].mean(axis=0))


def test_the_transfer_trains_a_fresh_head_on_the_source_encoder_frozen(store, monkeypatch):
    """Cross-MG transfer: MG dst acts with MG src's encoder, frozen, under a head of its own
    that starts at the study's MTD amplitude; the other MGs keep their trained models."""
    import torch

    from fedrl.agent.networks import encoder_vector
    from fedrl.studies import paper
    from fedrl.train.loop import Trainer

    s = Settings(presets=("ieee30",), seeds=1, rounds=1, episodes=1, transfer_rounds=1,
                 transfer_init=0.25, env={"k_steps": 8})
    run = store.run(s.config("ieee30", 0, mode="local"))
    final = run.final
    seen = {}
    train = Trainer.train

    def spy(tr, rounds=None):
        dst = tr.clients[1]
        with torch.no_grad():
            mu = dst.model.actor.net(dst.model.encoder(torch.zeros(1, tr.obs_dim)))[0]
        seen["amp"] = float(mu[dst.action_map.mtd].mean())
        seen["before"] = encoder_vector(dst.model).copy()
        out = train(tr, rounds)
        seen["after"] = encoder_vector(dst.model).copy()
        seen["others"] = [{k: v.clone() for k, v in c.model.state_dict().items()}
                          for i, c in enumerate(tr.clients) if i != 1]
        return out

    monkeypatch.setattr(Trainer, "train", spy)
    reported = []
    monkeypatch.setattr(store, "progress", lambda what, n: reported.append((what, n)))
    recall = paper._transfer(store, run, 0, 1, s)
    assert reported.count(("transfer", 1)) == 1           # the study's bar advances
    assert np.isnan(recall) or 0.0 <= recall <= 1.0     # NaN: the episode held no burst
    # the fresh head's mean amplitude is the study's (the policy mean's bias; a zero
    # observation adds only the head's small initial weights)
    assert seen["amp"] == pytest.approx(2 * 0.25 - 1, abs=0.05)
    src = torch.nn.utils.parameters_to_vector(
        [v for k, v in final["models"][0].items() if k.startswith("encoder.")])
    np.testing.assert_array_equal(seen["before"], src.numpy())
    np.testing.assert_array_equal(seen["after"], seen["before"])       # frozen
    for k, other in zip((0, 2, 3), seen["others"]):          # trained models, not learning
        for name, v in other.items():
            assert torch.equal(v, final["models"][k][name]), name
    # cached under the budget and the initial amplitude
    assert (run.folder.root / "transfer" / "0-1-r1-e1-a0.25.json").exists()
    monkeypatch.setattr(Trainer, "train", None)              # the cache: nothing trained
    again = paper._transfer(store, run, 0, 1, s)
    assert again == recall or (np.isnan(again) and np.isnan(recall))
    assert reported.count(("transfer", 1)) == 1           # a cached one trains nothing


def test_the_aggregation_probe_sees_the_server_s_uploads_and_changes_nothing(calibration30):
    """``byzantine --training``'s probe on a real round: every rule's error on the uploads the
    server aggregated, the attacker's deviation, and the run's own aggregation untouched."""
    from fedrl.studies.paper import RULES, AggregationProbe
    from fedrl.train.loop import Trainer

    cfg = TrainConfig(rounds=1, episodes=1, aggregator="fedavg", byzantine=1,
                      byz_attack="scaled", env={"k_steps": 8})
    plain, probed = (Trainer(cfg, None, calibration=calibration30) for _ in range(2))
    probe = AggregationProbe(probed)
    plain.run_round(0)
    probed.run_round(0)
    row = probe.pop_row()
    assert row["round"] == 0 and set(row["error"]) == set(RULES)
    # the scaled attacker uploads -10 x its update: about 10 honest norms from the honest mean
    assert row["deviation"][0] > 5.0
    assert row["error"]["reward_weighted"] < 0.1 * row["error"]["fedavg"]
    np.testing.assert_array_equal(plain.global_vec, probed.global_vec)   # FedAvg kept
    assert probe.pop_row() is None
    plain.close()
    probed.close()


def test_a_store_lock_held_by_another_process_is_waited_for(tmp_path):
    """``exclusive`` across processes: a lock another process holds makes this one wait (and
    say so once), and is free again the moment that process ends."""
    import subprocess
    import sys
    import time

    from fedrl.studies.runs import exclusive

    lock = tmp_path / "locks" / "x.lock"
    ready = tmp_path / "ready"
    code = ("import sys, time, pathlib\n"
            "from fedrl.studies.runs import exclusive\n"
            "with exclusive(pathlib.Path(sys.argv[1])):\n"
            "    pathlib.Path(sys.argv[2]).touch()\n"
            "    time.sleep(1.0)\n")
    child = subprocess.Popen([sys.executable, "-c", code, str(lock), str(ready)])
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert child.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        waited = []
        t0 = time.monotonic()
        with exclusive(lock, lambda: waited.append(time.monotonic())):
            held_until = time.monotonic()
            assert child.poll() is not None or held_until - t0 > 0.2
        assert len(waited) == 1
        with exclusive(lock, lambda: waited.append(0.0)):     # free now: no wait
            pass
        assert len(waited) == 1
    finally:
        child.wait(timeout=60)


def test_a_run_another_process_is_training_is_waited_for_and_reused(store):
    """Two studies on one store: the second asks for a run while the first holds its lock
    and trains it; the second waits, says so, counts the run's rounds as done and returns
    the first one's run instead of training the same folder again."""
    import threading

    cfg = TrainConfig.from_dict({**TINY.config("ieee30", 0).to_dict(), "envs": store.envs})
    folder = store.folder(cfg)
    notes, rounds = [], []
    waiting = threading.Event()
    second = RunStore(store.root, progress=lambda what, n: rounds.append((what, n)),
                      notify=lambda msg: (notes.append(msg), waiting.set()))
    got = {}
    with store.locked(folder.root):          # the first study holds the run
        worker = threading.Thread(target=lambda: got.setdefault("run", second.run(cfg)))
        worker.start()
        assert waiting.wait(60), "the second store did not wait for the lock"
        assert not store.is_finished(cfg) and worker.is_alive()
        first = store._train(cfg, folder, None)            # ... and trains it meanwhile
        stamp = (folder.final / "model.pt").stat().st_mtime_ns
    worker.join(60)
    assert not worker.is_alive()
    assert len(notes) == 1 and folder.root.name in notes[0]
    assert rounds == [("round", cfg.rounds)]
    assert got["run"].metrics == first.metrics
    assert (folder.final / "model.pt").stat().st_mtime_ns == stamp     # not trained again


def _rows(run) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in run.metrics]


def test_runs_trained_side_by_side_in_worker_processes_equal_the_serial_ones(store, tmp_path,
                                                                          calibration30):
    """``--jobs 2``: fl-vs-local's two runs trained at once, each in a worker process, give
    the very metrics the serial path gives, every round is counted once, and the study then
    finds them finished; so do two cross-MG transfers; a run that fails in a worker is named
    in the error."""
    from dataclasses import replace

    from fedrl.studies.parallel import StudyRunError, train_runs

    s = replace(TINY, rounds=2)
    configs = plan("fl-vs-local", s)
    rounds = []
    trained = train_runs(store, configs, jobs=2, progress=lambda what, n: rounds.append(n))
    assert sorted(trained) == sorted(store.folder(c).root.name for c in configs)
    assert sum(rounds) == sum(c.rounds for c in configs)
    assert all(store.is_finished(c) for c in configs)
    assert train_runs(store, configs, jobs=2) == []                 # nothing left to train
    serial = RunStore(tmp_path / "serial")
    cal = serial.root / "calibrations" / f"ieee30-s0-{_hash(TINY.env)}.json"
    cal.parent.mkdir(parents=True)
    cal.write_text(json.dumps(calibration30))
    for c in configs:
        assert _rows(serial.run(c)) == _rows(store.run(c))
    # two of the Non-FL run's cross-MG transfers, made side by side, equal the serial ones
    from fedrl.studies.paper import _transfer, transfer_path, transfers
    from fedrl.studies.parallel import train_transfers

    t = replace(s, transfer_rounds=1)
    pairs = transfers("fl-vs-local", store, t)
    assert len(pairs) == 16 and {p[0].mode for p in pairs} == {"local"}   # 4 x 4 MGs
    made = []
    assert len(train_transfers(store, pairs[1:3], t, jobs=2,
                               progress=lambda what, n: made.append(what))) == 2
    assert made == ["transfer", "transfer"]
    for cfg, src, dst in pairs[1:3]:
        cached = json.loads(transfer_path(store.folder(cfg).root, src, dst, t).read_text())
        assert cached["stealthy_burst_recall"] == _transfer(serial, serial.run(cfg), src, dst, t)
    bad = replace(TINY, rounds=3).config("ieee30", 0, mode="local")
    folder = store.folder(bad)
    folder.root.mkdir(parents=True)
    folder.write_config(TrainConfig.from_dict({**bad.to_dict(), "rounds": 7}).to_dict(), {})
    with pytest.raises(StudyRunError, match=f"{folder.root.name}: .*another configuration"):
        train_runs(store, [bad], jobs=2)


def test_a_killed_worker_is_named_with_its_signal(store):
    """A worker killed from outside (SIGKILL, the OOM killer) sends nothing back: the error
    names the run and the signal, not an empty EOFError."""
    import multiprocessing as mp
    from dataclasses import replace

    from fedrl.studies.parallel import StudyRunError, train_runs

    def kill_it(message: str) -> None:
        for proc in mp.active_children():
            if proc.name.startswith("brfed-study-"):
                os.kill(proc.pid, signal.SIGKILL)
    cfg = replace(TINY, rounds=2).config("ieee30", 0, mode="local")
    with pytest.raises(StudyRunError, match=f"{store.folder(cfg).root.name}: the worker was "
                                            "killed by SIGKILL"):
        train_runs(store, [cfg], jobs=2, notify=kill_it)


def test_the_tornado_names_each_level_at_its_bar_s_outer_end(tmp_path):
    """Labels sit at the bars' ends, never on the base line over both bars: one per level on
    opposite sides, one combined at the far end when both lie on one side, one for a factor
    whose levels both equal the base."""
    from fedrl.studies.paper import plot_tornado
    b = 0.85
    res = {"ieee30": {"base": {"eta_q": b, "stealthy_burst_recall": 0.99}, "factors": {
        "opposite": {"levels": [["1", 0.80, 0.9], ["3", 0.88, 1.0]], "eta_q_range_pct": 9.4},
        "one side": {"levels": [["0.2", 0.86, 1.0], ["0.7", 0.87, 1.0]],
                     "eta_q_range_pct": 2.4},
        "high = base": {"levels": [["0.1", 0.84, 1.0], ["0.45", b, 0.99]],
                        "eta_q_range_pct": 1.2},
        "inert": {"levels": [["2", b, 0.99], ["8", b, 0.99]], "eta_q_range_pct": 0.0}}}}
    out = tmp_path / "fig_tornado.png"
    placed = plot_tornado(res, out)
    assert out.stat().st_size > 10_000
    by = {}
    for factor, text, x, ha in placed["ieee30"]:
        by.setdefault(factor, []).append((text, x, ha))
    assert by["opposite"] == [("1", 0.80, "right"), ("3", 0.88, "left")]
    assert by["one side"] == [("0.2 / 0.7", 0.87, "left")]
    assert by["high = base"] == [("0.1", 0.84, "right"), ("0.45 (= base)", b, "left")]
    assert by["inert"] == [("2 / 8 (both = base)", b, "left")]


def test_mean_std_keeps_each_seed_s_value_and_seed_samples_mirrors_the_result():
    from fedrl.studies.report import mean_std, seed_samples
    ms = mean_std(iter([1.0, None, 3.0, float("nan")]))
    assert tuple(ms) == (2.0, 1.0)                       # population std, NaN and None left out
    assert ms.samples[:3] == (1.0, None, 3.0) and np.isnan(ms.samples[3])
    empty = mean_std([])
    assert np.isnan(empty).all() and empty.samples == ()
    tree = {"ieee30": {"fl": {"recall": mean_std([0.5, 0.7]), "label": "x"}, "n": 3.0}}
    assert seed_samples(tree) == {"ieee30": {"fl": {"recall": [0.5, 0.7]}}}
    assert seed_samples({"n": 3.0}) is None


# --------------------------------------------------------------------------- the whole set
def test_the_whole_set_plans_every_study_on_each_preset_and_each_run_once():
    from fedrl.studies.full import FULL_SET, full_set, probed_of, runs_of
    from fedrl.studies.paper import probed_keys

    s = Settings(presets=("ieee30", "ieee118"), seeds=3, rounds=100, episodes=10,
                 transfer_rounds=5)
    parts = full_set(s)
    assert [(p.preset, p.study) for p in parts] == \
        [(p, st) for p in ("ieee30", "ieee118") for st in FULL_SET]
    byz = [p for p in parts if p.study == "byzantine"]
    assert all(p.settings.rounds == 20 and p.settings.episodes == 6 for p in byz)
    assert all(p.settings.rounds == 100 and p.settings.presets == (p.preset,)
               for p in parts if p.study != "byzantine")
    runs = runs_of(parts)
    keys = [c.key() for c in runs]
    assert len(set(keys)) == len(keys)
    for p in parts:                        # every part's run is in the union
        assert {c.key() for c in plan(p.study, p.settings)} <= set(keys)
    # each preset: 33 runs of 100 rounds (the FL and Non-FL runs, 4 more rules, 3 DP levels,
    # 2 trim ratios, over 3 seeds) and the Byzantine study's 39 runs of 20 rounds
    assert len(runs) == 2 * (33 + 39)
    assert sum(c.rounds for c in runs) == 2 * (33 * 100 + 39 * 20)
    assert runs[0].key() == s.config("ieee30", 0).key()      # the FL run first
    assert probed_of(parts) == probed_keys("byzantine", byz[0].settings) | \
        probed_keys("byzantine", byz[1].settings)
    with pytest.raises(ValueError, match="byzantine_rounds"):
        full_set(s, byzantine_rounds=0)


def test_study_all_dry_run_makes_nothing_and_counts_the_runs(tmp_path, capsys):
    from fedrl.cli import main

    root = tmp_path / "store"
    args = ["study", "all", "--presets", "ieee30", "--seeds", "1", "--root", str(root),
            "--dry-run"]
    assert main(args + ["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert not root.exists()
    assert out["runs"] == out["to_train"] == 11 + 13         # 11 full runs, 13 Byzantine
    assert out["rounds_to_train"] == 11 * 100 + 13 * 20
    assert out["transfer_rounds_to_train"] == {"ieee30": 16 * 5}   # 4 MGs: 16 pairs
    assert out["estimated_training_s"] == pytest.approx(
        (11 * 100 + 13 * 20 + 16 * 5) * out["seconds_per_round"]["ieee30"])
    rows = {r["study"]: r for r in out["parts"]}
    assert list(rows)[:2] == ["fl-vs-local", "islanding"]
    assert rows["islanding"]["runs"] == 2 and rows["islanding"]["new"] == 0  # fl-vs-local's
    assert sum(r["new"] for r in out["parts"]) == sum(r["to_train"] for r in out["parts"]) \
        == 24
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "24 training runs, 24 to train" in text and "estimated training time" in text
    # shorter episodes: the estimate scales with the steps
    assert main(args + ["--json", "--k-steps", "12"]) == 0
    short = json.loads(capsys.readouterr().out)
    assert short["estimated_training_s"] == pytest.approx(out["estimated_training_s"] / 4)
    assert main(["study", "all", "--presets", "ieee30,ieee30", "--dry-run"]) == 2


def test_the_dry_run_counts_a_finished_run_s_missing_transfers_and_trains_nothing(tmp_path,
                                                                                  monkeypatch):
    from fedrl.studies.full import full_set, pending_transfers
    from fedrl.studies.paper import transfer_path

    store = RunStore(tmp_path)
    s = Settings(presets=("ieee30",), seeds=2, rounds=100, episodes=10, transfer_rounds=5)
    parts = full_set(s)
    done = s.config("ieee30", 0, mode="local")          # seed 0's Non-FL run finished
    folder = store.folder(done)
    (folder.root / "final").mkdir(parents=True)
    (folder.root / "final" / "model.pt").write_bytes(b"")
    mgs = {f"mg_{i}": {} for i in range(1, 4)}          # a 3-MG run: 9 pairs
    (folder.root / "metrics.jsonl").write_text(json.dumps({"round": 0, "clients": mgs}) + "\n")
    for src, dst in ((0, 0), (1, 2)):                   # two of them made already
        path = transfer_path(folder.root, src, dst, s)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("{}")

    def no_training(*a, **k):
        raise AssertionError("the dry run trained a run")
    monkeypatch.setattr(RunStore, "_train", no_training)
    # seed 0: 9 - 2 pairs; seed 1 (not trained): every pair of a 4-MG cluster
    assert pending_transfers(store, parts) == {"ieee30": (9 - 2 + 16) * 5}


@pytest.mark.parametrize("jobs", [1, 2])
def test_study_all_runs_the_studies_in_order_and_logs_each_part(tmp_path, monkeypatch, capsys,
                                                                 jobs):
    """The orchestration (the studies themselves are tested above): with --jobs 2 the
    preset's runs (the Byzantine attack runs with the probe) and transfers are made first,
    then every study runs on the preset's settings and writes ROOT/PRESET/STUDY; all.json
    logs each part as it ends, one log per set of settings over its invocations; Ctrl-C and
    a failure (a run's or any other, in a study or in the training) end with their exit codes
    and the log of the parts that finished."""
    import fedrl.studies as studies
    import fedrl.studies.ledger as ledger_module
    import fedrl.studies.paper as paper
    import fedrl.studies.parallel as parallel
    from fedrl.cli import main
    from fedrl.studies.full import FULL_SET

    calls = []
    fail = {"study": None, "train": None}

    def fake_study(name, store, s, out, *, started=None):
        calls.append(("study", name, s.presets, s.rounds, s.episodes, str(out)))
        if fail["study"] is not None and name == fail["study"][0]:
            if fail["study"][1] == "SIGTERM":        # `kill PID`: handled as Ctrl-C
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)
                raise AssertionError("SIGTERM was not handled")
            raise fail["study"][1]
        return {"wall_s": 0.0}

    def fake_train(store, configs, *, jobs, probed=frozenset(), progress=None, notify=None):
        calls.append(("train", len(configs), frozenset(probed)))
        # the rounds' progress refreshes the log (every time here: BEAT_S is 0)
        time.sleep(0.15)
        progress("round", 1)
        (entry,) = [x for s in json.loads((root / "all.json").read_text())["sets"]
                    for x in s["invocations"] if x.get("pid") == os.getpid()
                    and x["outcome"] == "running"]
        assert entry["wall_s"] >= 0.1
        if fail["train"] is not None:
            raise fail["train"]
        return []

    def fake_transfers(store, transfers, settings, *, jobs, progress=None, notify=None):
        calls.append(("transfers", transfers, settings.transfer_rounds, settings.rounds))
        return []

    monkeypatch.setattr(ledger_module, "BEAT_S", 0.0)
    real_synthetic = studies.byzantine_study
    monkeypatch.setattr(studies, "byzantine_study", lambda: real_synthetic(dim=20, seeds=2))
    monkeypatch.setattr(paper, "run_study", fake_study)
    monkeypatch.setattr(paper, "transfers",
                        lambda study, store, s: [(study, s.transfer_rounds, s.presets)])
    monkeypatch.setattr(parallel, "train_runs", fake_train)
    monkeypatch.setattr(parallel, "train_transfers", fake_transfers)
    root = tmp_path / "root"
    args = ["study", "all", "--presets", "ieee30", "--seeds", "1", "--root", str(root),
            "--jobs", str(jobs), "--quiet"]
    assert main(args) == 0
    studies_run = [c for c in calls if c[0] == "study"]
    assert [c[1] for c in studies_run] == list(FULL_SET)
    assert all(c[2] == ("ieee30",) and c[5] == str(root / "ieee30") for c in studies_run)
    assert [c[3:5] for c in studies_run if c[1] == "byzantine"] == [(20, 6)]
    assert all(c[3:5] == (100, 10) for c in studies_run if c[1] != "byzantine")
    if jobs == 2:
        assert calls[0] == ("train", 24, paper.probed_keys(
            "byzantine", Settings(presets=("ieee30",), seeds=1, rounds=20)))
        # fl-vs-local's transfers, at its settings: 5 head-training rounds, runs of 100
        assert calls[1] == ("transfers", [("fl-vs-local", 5, ("ieee30",))], 5, 100)
    else:
        assert [c[0] for c in calls] == ["study"] * len(FULL_SET)
    log = json.loads((root / "all.json").read_text())
    (one_set,) = log["sets"]
    (run,) = one_set["invocations"]
    assert run["outcome"] == "finished" and run["to_train"] == 24
    assert run["pid"] == os.getpid() and run["id"].startswith(run["host"])
    assert not list((root / "locks").glob("all.json.*.alive"))    # released at the end
    assert one_set["settings"]["byzantine_rounds"] == 20
    phases = [p["phase"] for p in run["phases"]]
    assert phases == (["train ieee30"] if jobs == 2 else []) + \
        [f"{st} ieee30" for st in FULL_SET] + ["byzantine synthetic"]
    assert one_set["wall_s_total"] == run["wall_s"] >= sum(p["wall_s"] for p in run["phases"]) \
        - 1
    assert (root / "byzantine-synthetic" / "result.json").exists()
    assert (root / "byzantine-synthetic" / "result.png").exists()
    assert "brfed study all: 8 studies in" in capsys.readouterr().out

    # each later invocation of the same set is logged after the earlier ones
    cases = [("study", KeyboardInterrupt(), 130, "interrupted in aggregation ieee30"),
             ("study", "SIGTERM", 143, "interrupted in aggregation ieee30"),
             ("study", parallel.StudyRunError("run X: boom"), 3,
              "failed in aggregation ieee30: run X: boom"),
             ("study", RuntimeError("no probe"), 3,
              "failed in aggregation ieee30: RuntimeError: no probe")]
    if jobs == 2:
        cases.append(("train", parallel.StudyRunError("run Y: bust"), 3,
                      "failed in the ieee30 training runs: run Y: bust"))
    def unhandled(signum, frame):        # reached only if the command did not handle it
        raise AssertionError("SIGTERM reached the test's own handler")
    before = signal.signal(signal.SIGTERM, unhandled)
    for n, (where, exc, code, outcome) in enumerate(cases):
        fail.update(study=None, train=None)
        fail[where] = ("aggregation", exc) if where == "study" else exc
        assert main(args) == code
        assert signal.getsignal(signal.SIGTERM) == unhandled       # restored after the command
        err = capsys.readouterr().err
        assert outcome.split(": ")[0].split(" in ")[1] in err
        assert "the same command resumes" in err
        (one_set,) = json.loads((root / "all.json").read_text())["sets"]
        assert len(one_set["invocations"]) == n + 2
        last = one_set["invocations"][-1]
        assert last["outcome"] == outcome
        if where == "study":
            assert [p["phase"] for p in last["phases"]][-1] == "detection ieee30"
        else:
            assert last["phases"] == []
    signal.signal(signal.SIGTERM, before)
    # another set (other settings) gets a log of its own beside the first
    fail.update(study=None, train=None)
    capsys.readouterr()
    assert main(args + ["--byzantine-rounds", "5", "--json"]) == 0
    sets = json.loads((root / "all.json").read_text())["sets"]
    assert [len(x["invocations"]) for x in sets] == [len(cases) + 1, 1]
    # --json prints the invocation's log entry, and nothing else, on stdout
    printed = json.loads(capsys.readouterr().out)
    assert printed == sets[1]["invocations"][0] and printed["outcome"] == "finished"
    assert {"id", "started", "wall_s", "phases", "runs", "to_train"} <= set(printed)
    # a log in the first release's one-set layout is kept as a set of its own
    old = {"settings": {"presets": ["ieee30"], "jobs": 2}, "invocations": [{"wall_s": 5.0}]}
    (root / "all.json").write_text(json.dumps(old))
    assert main(args) == 0
    sets = json.loads((root / "all.json").read_text())["sets"]
    assert sets[0] == old and len(sets) == 2
