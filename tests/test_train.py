"""Training the defender: one federation round checked against its definition (FedAvg of equal
clients is the mean upload, DP applied and accounted, a Byzantine client excluded), structural
privacy of the uploads, determinism (same seed, resume, environment copies), the command line
and its bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import fresh_python

from fedrl.cli import main
from fedrl.cli.common import InputError
from fedrl.privacy import cumulative_epsilon
from fedrl.train.config import ConfigError, TrainConfig
from fedrl.train.loop import Trainer
from fedrl.train.runfolder import RunFolder

TIMING = ("wall_s", "env_s", "learn_s", "env_steps_per_s")


def _trainer(calibration30, **kw) -> Trainer:
    run = kw.pop("run", None)
    cfg = TrainConfig(rounds=kw.pop("rounds", 2), episodes=kw.pop("episodes", 1), **kw)
    return Trainer(cfg, run, calibration=calibration30)


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING}


def _uploads(tr: Trainer) -> np.ndarray:
    d = (len(tr.last_uploads[0]) - 24) // 4
    return np.stack([np.frombuffer(u[:4 * d], np.float32) for u in tr.last_uploads])


def test_a_fedavg_round_of_equal_clients_applies_the_mean_upload(calibration30):
    tr = _trainer(calibration30, aggregator="fedavg")
    before = tr.global_vec.astype(np.float64).copy()
    row = tr.run_round(0)
    ups = _uploads(tr)
    assert row["aggregation"]["weights"] == pytest.approx([0.25] * 4)   # equal n_i
    assert tr.global_vec == pytest.approx((before + ups.astype(np.float64).mean(axis=0))
                                          .astype(np.float32), abs=1e-7)
    assert np.all(np.linalg.norm(ups, axis=1) > 0)      # every client moved its encoder
    tr.close()


def test_uploads_are_structurally_private(calibration30):
    """Heterogeneous MGs (action sizes 11, 13, 11, 11): every upload has the same byte length
    and holds only the encoder's parameters and the three scalars."""
    tr = _trainer(calibration30)
    tr.run_round(0)
    sizes = {c.name: c.act_dim for c in tr.clients}
    assert len(set(sizes.values())) > 1
    n_enc = sum(p.numel() for p in tr.clients[0].model.encoder.parameters())
    assert {len(u) for u in tr.last_uploads} == {4 * n_enc + 3 * 8}
    tail = [np.frombuffer(u[4 * n_enc:], np.float64) for u in tr.last_uploads]
    for t in tail:
        assert t[2] == 48.0 and 0.0 <= t[1] <= 1.0          # n_i, eta_q
    tr.close()


def test_dp_noise_is_applied_and_accounted(calibration30):
    tr = _trainer(calibration30, dp_sigma=0.05, dp_clip=0.01, aggregator="fedavg")
    rows = [tr.run_round(r) for r in range(2)]
    ups = _uploads(tr)
    d = ups.shape[1]
    # clipped to 0.01, then N(0, 0.05^2 I): the norm is ~ 0.05 sqrt(d), far above the clip
    assert np.linalg.norm(ups, axis=1) == pytest.approx(0.05 * np.sqrt(d), rel=0.05)
    assert rows[-1]["epsilon"] == pytest.approx(cumulative_epsilon(0.05, 0.01, 2, 1e-5)[0])
    tr.close()


@pytest.mark.parametrize("rule", ["reward_weighted", "krum", "median"])
def test_a_byzantine_client_is_kept_out_by_the_robust_rules(calibration30, rule):
    tr = _trainer(calibration30, aggregator=rule, byzantine=1, byz_attack="scaled")
    before = tr.global_vec.astype(np.float64).copy()
    row = tr.run_round(0)
    ups = _uploads(tr).astype(np.float64)
    agg = row["aggregation"]
    assert agg["byzantine"] == [3]
    honest = ups[:3].mean(axis=0)
    moved = tr.global_vec.astype(np.float64) - before
    # the scaled attacker's upload is -10 x its own: FedAvg would be pulled far off
    fedavg = ups.mean(axis=0)
    assert np.linalg.norm(moved - honest) < 0.5 * np.linalg.norm(fedavg - honest)
    if rule != "median":
        assert agg["weights"][3] == 0.0
    tr.close()


def test_the_same_seed_gives_the_same_rounds_and_a_new_seed_others(calibration30):
    a = _trainer(calibration30)
    b = _trainer(calibration30)
    c = _trainer(calibration30, seed=1, env={})
    ra, rb = [_strip(a.run_round(r)) for r in range(2)], [_strip(b.run_round(r))
                                                            for r in range(2)]
    assert ra == rb
    assert _strip(c.run_round(0))["mean_reward"] != ra[0]["mean_reward"]
    for t in (a, b, c):
        t.close()


def test_modes_local_and_central_and_the_central_critic_run(calibration30):
    for kw in ({"mode": "local"}, {"mode": "central"}, {"critic": "central"}):
        tr = _trainer(calibration30, **kw)
        row = tr.run_round(0)
        assert np.isfinite(row["mean_reward"])
        if kw.get("mode") == "central":
            enc = {id(c.model.encoder) for c in tr.clients}
            assert len(enc) == 1                              # one encoder for all
        if kw.get("mode") == "local":
            assert row["aggregation"] == {} and tr.global_vec is None
        tr.close()


def test_resuming_from_a_checkpoint_continues_exactly(calibration30, tmp_path):
    full = _trainer(calibration30, rounds=4, run=RunFolder(tmp_path / "full"))
    full.train()
    part = _trainer(calibration30, rounds=4, run=RunFolder(tmp_path / "part"))
    part.train(rounds=2)
    part.close()
    again = _trainer(calibration30, rounds=4, run=RunFolder(tmp_path / "part"))
    done, state = again.run.latest_checkpoint()
    assert done == 2
    again.load_state_dict(state)
    again.train()
    want = [_strip(r) for r in full.run.read_metrics()]
    got = [_strip(r) for r in again.run.read_metrics()]
    assert got == want and len(got) == 4
    assert (tmp_path / "part" / "final" / "model.pt").exists()
    full.close()
    again.close()


def test_more_environment_copies_change_the_speed_not_the_result(calibration30, monkeypatch):
    """Two copies split the round's episodes, each choosing its own actions in its worker,
    and then share out the clients' PPO updates (the trainer's process neither acts nor
    updates): the same rounds, bit for bit, as one copy here (round 1 acts with the models
    the workers updated in round 0)."""
    import fedrl.agent.rollout as rollout
    import fedrl.train.loop as loop
    one = _trainer(calibration30, episodes=4)           # copy j runs episodes j, j + 2
    two = _trainer(calibration30, episodes=4, envs=2)
    expected = [_strip(one.run_round(r)) for r in range(2)]

    def not_here(*args):
        raise AssertionError("the trainer's process did a worker's job")
    monkeypatch.setattr(rollout, "act", not_here)
    monkeypatch.setattr(loop, "ppo_update", not_here)
    assert [_strip(two.run_round(r)) for r in range(2)] == expected
    for a, b in zip(one.clients, two.clients):
        assert all(torch.equal(x, y) for x, y in zip(a.model.state_dict().values(),
                                                     b.model.state_dict().values()))
        sa, sb = a.optimizer.state_dict(), b.optimizer.state_dict()
        assert sa["param_groups"] == sb["param_groups"] and sa["state"].keys() == sb["state"].keys()
        assert all(torch.equal(torch.as_tensor(v), torch.as_tensor(sb["state"][k][name]))
                   for k in sa["state"] for name, v in sa["state"][k].items())
    with pytest.raises(ValueError, match="2 argument tuples"):
        two.vec.run(rollout.collect_episodes, [()])
    one.close()
    two.close()


def test_worker_updates_of_a_label_flipping_client_resume_as_one_process_runs(calibration30,
                                                                              tmp_path,
                                                                              monkeypatch):
    """The workers' PPO updates with a Byzantine client that trains on negated rewards,
    across a checkpoint and a resume at two copies: the rounds and final models of one
    process running straight through (the resumed trainer's process neither acts nor
    updates)."""
    import fedrl.agent.rollout as rollout
    import fedrl.train.loop as loop
    kw = {"episodes": 2, "rounds": 2, "byzantine": 1, "byz_attack": "label_flip",
          "env": {"k_steps": 12}}
    full = _trainer(calibration30, run=RunFolder(tmp_path / "one"), **kw)
    full.train()

    def not_here(*args):
        raise AssertionError("the trainer's process did a worker's job")
    monkeypatch.setattr(rollout, "act", not_here)
    monkeypatch.setattr(loop, "ppo_update", not_here)
    part = _trainer(calibration30, run=RunFolder(tmp_path / "two"), envs=2, **kw)
    part.train(rounds=1)
    part.close()
    again = _trainer(calibration30, run=RunFolder(tmp_path / "two"), envs=2, **kw)
    done, state = again.run.latest_checkpoint()
    assert done == 1
    again.load_state_dict(state)
    again.train()
    assert [_strip(r) for r in again.run.read_metrics()] == \
        [_strip(r) for r in full.run.read_metrics()]
    for a, b in zip(full.clients, again.clients):
        assert all(torch.equal(x, y) for x, y in zip(a.model.state_dict().values(),
                                                     b.model.state_dict().values()))
    full.close()
    again.close()


def test_environment_workers_leave_ctrl_c_to_the_trainer_and_close_mid_rollout(calibration30):
    """Ctrl-C reaches the whole process group; the workers ignore it from birth (their
    SIGINT disposition, read from /proc), so only the trainer answers, with one line and a
    checkpoint. Closing with a round's rollouts still in flight drains them and ends every
    worker."""
    from pathlib import Path

    from fedrl.agent.rollout import collect_episodes
    # Python's own Ctrl-C handler, whatever the test runner inherited (a runner started in the
    # background of a shell without job control inherits SIGINT ignored, which would make the
    # workers' check below pass for the wrong reason)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        tr = _trainer(calibration30, episodes=2, envs=2)
        procs = list(tr.vec._procs)
        try:
            for proc in procs:
                status = Path(f"/proc/{proc.pid}/status").read_text()
                ignored = int(next(line for line in status.splitlines()
                                   if line.startswith("SigIgn:")).split()[1], 16)
                assert ignored & (1 << (signal.SIGINT - 1)), "a worker would print a traceback"
            assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # untouched
            tr.vec.start(collect_episodes, tr.rollout_args(0))  # a round's rollouts in flight
        finally:
            tr.close()                                 # their answers are still to come
    finally:
        signal.signal(signal.SIGINT, inherited)
    for proc in procs:
        proc.join(timeout=10)
        assert proc.exitcode == 0


def test_config_validation_names_the_field(monkeypatch):
    with pytest.raises(ConfigError, match="rounds"):
        TrainConfig(rounds=0)
    with pytest.raises(ConfigError, match="dp-sigma"):
        TrainConfig(dp_sigma=-1.0)
    with pytest.raises(ConfigError, match="aggregator"):
        TrainConfig(aggregator="mean")
    with pytest.raises(ConfigError, match="mode fl"):
        TrainConfig(mode="local", byzantine=1)
    with pytest.raises(ConfigError, match="environment options"):
        TrainConfig(env={"nope": 1})
    cfg = TrainConfig(rounds=7)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert TrainConfig(envs=2).key() == TrainConfig().key() != cfg.key()
    with pytest.raises(ConfigError, match="mtd_dist"):
        TrainConfig(mtd_dist="tanh")
    with pytest.raises(ConfigError, match="amplitude"):
        TrainConfig(mtd_dist="beta", mtd_action="setpoint")
    assert TrainConfig(mtd_dist="beta").key() != TrainConfig().key()
    # the key covers the environment's resolved settings: a default spelled out is the same
    # run, a changed one (or a new RUN_VERSION, for a change of the code) is not
    from fedrl.env import EnvConfig
    from fedrl.train import config as train_config
    same = TrainConfig(env={"warmup_mtd_fraction": EnvConfig.warmup_mtd_fraction})
    assert same.key() == TrainConfig().key()
    assert TrainConfig(env={"warmup_mtd_fraction": 0.0}).key() != TrainConfig().key()
    before = TrainConfig().key()
    monkeypatch.setattr(train_config, "RUN_VERSION", train_config.RUN_VERSION + 1)
    assert TrainConfig().key() != before


def test_a_beta_amplitude_run_trains_and_its_deployed_amplitude_is_the_mode(calibration30):
    from fedrl.train.evaluate import TrainedPolicy, evaluate
    tr = _trainer(calibration30, rounds=1, mtd_dist="beta", mtd_init=0.9)
    assert all("actor.log_conc" in c.model.state_dict() for c in tr.clients)
    tr.train()
    state = tr.final_state()
    pol = TrainedPolicy.from_final(state)
    assert all(mm.actor.beta is not None for mm in pol.models)
    ev = evaluate(state, episodes=1, baselines=(), trained=("trained", "trained_sampled"))
    for name in ("trained", "trained_sampled"):
        assert 0.0 < ev["policies"][name]["mtd_effort"] <= 1.0
    tr.close()


def test_the_ablations_override_only_their_part_of_the_mean_action(calibration30):
    from fedrl.env import make_env
    from fedrl.env.policies import make_policy, run_episodes
    from fedrl.train.evaluate import ABLATIONS, TrainedPolicy, evaluate
    tr = _trainer(calibration30, rounds=1)
    tr.train()
    state = tr.final_state()
    tr.close()
    env = make_env("ieee30", seed=0, calibration=state["calibration"])
    obs, _ = env.reset(seed=11)
    acts = {name: TrainedPolicy.from_final(state, seed=5, ablation=name)(env, obs, {})
            for name in ABLATIONS}
    base = TrainedPolicy.from_final(state, seed=5)(env, obs, {})
    maps = TrainedPolicy.from_final(state).action_maps
    for a, amap in zip(state["agents"], maps):
        sl, hi = amap.amplitude, amap.high[amap.amplitude]
        full = acts["trained_full_mtd"][a]
        # each device at its full set-point, in the direction trained drew with the same coins
        assert np.array_equal(np.abs(full[sl]), hi) and (full[sl] * base[a][sl] >= 0).all()
        assert np.array_equal(np.delete(full, np.r_[sl]), np.delete(base[a], np.r_[sl]))
        no_island = acts["trained_no_island"][a]
        assert no_island[-1] == 0.0 and np.array_equal(no_island[:-1], base[a][:-1])
        only = acts["trained_mtd_only"][a]
        assert np.array_equal(only[sl], base[a][sl])
        assert not np.delete(only, np.r_[sl]).any()
    # paired: trained_full_mtd moves the D-FACTS devices exactly as max_mtd does, step by step
    logs = {name: run_episodes(env, pol, 1, seed=21) for name, pol in (
        ("full", TrainedPolicy.from_final(state, seed=9, ablation="trained_full_mtd")),
        ("max", make_policy("max_mtd", 9)),
        ("no_island", TrainedPolicy.from_final(state, seed=9, ablation="trained_no_island")))}
    for r_full, r_max, r_ni in zip(logs["full"], logs["max"], logs["no_island"]):
        for a, amap in zip(state["agents"], maps):
            sl = amap.amplitude
            assert np.array_equal(r_full["actions"][a][sl], r_max["actions"][a][sl])
            assert r_ni["actions"][a][-1] == 0.0
    ev = evaluate(state, episodes=1, baselines=("max_mtd",), trained=ABLATIONS)
    assert list(ev["policies"]) == [*ABLATIONS, "max_mtd"]
    for p in ev["policies"].values():
        per = p["per_mg"].values()
        for k in ("stealthy_bursts", "stealthy_bursts_missed", "stealthy_bursts_missed_islanded"):
            assert p[k] == sum(m[k] for m in per)
        for m in per:
            assert 0 <= m["stealthy_bursts_missed_islanded"] <= m["stealthy_bursts_missed"] \
                <= m["stealthy_bursts"]
            if m["stealthy_bursts"]:
                assert m["stealthy_burst_recall"] == pytest.approx(
                    1 - m["stealthy_bursts_missed"] / m["stealthy_bursts"])
    assert ev["policies"]["max_mtd"]["stealthy_bursts_missed_islanded"] == 0   # never islands
    assert ev["policies"]["trained_full_mtd"]["mtd_effort"] == pytest.approx(
        ev["policies"]["max_mtd"]["mtd_effort"])
    with pytest.raises(ValueError, match="unknown trained variants"):
        evaluate(state, episodes=1, baselines=(), trained=("trained_max",))
    with pytest.raises(TypeError, match="not a string"):
        evaluate(state, episodes=1, baselines=(), trained="trained_full_mtd")
    with pytest.raises(ValueError, match="mean action"):
        TrainedPolicy.from_final(state, deterministic=False, ablation="trained_full_mtd")
    other = {**state, "config": {**state["config"], "mtd_action": "setpoint"}}
    with pytest.raises(ValueError, match="this run has mtd_action = 'setpoint'"):
        evaluate(other, episodes=1, baselines=(), trained=ABLATIONS)


# ---------------------------------------------------------------------------- the CLI
def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("argv, words", [
    (["train", "--rounds", "0"], "rounds must be an integer >= 1, got 0"),
    (["train", "--byz-attack", "ipm"], "--byz-attack needs --byzantine K"),
    (["train", "--byz-start", "3"], "--byz-start needs --byzantine K"),
    (["train", "--dp-sigma", "-0.1"], "dp-sigma"),
    (["train", "--episodes", "3", "--envs", "2"], "multiple of envs"),
    (["train", "--byzantine", "5"], "byzantine"),
    (["evaluate", "/no/such/run"], "not a run folder"),
])
def test_bad_training_input_is_one_line_and_exit_2(capsys, tmp_path, argv, words):
    if argv[0] == "train":
        argv = argv + ["--out", str(tmp_path / "r"), "--quiet"]
    code, _, err = run(capsys, *argv)
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1


def _write_run(tmp_path, calibration30, name="r", rounds=2):
    folder = RunFolder(tmp_path / name)
    folder.check_fresh()
    cfg = TrainConfig(rounds=rounds, episodes=1)
    (folder.root / "calibration.json").write_text(json.dumps(calibration30))
    folder.write_config(cfg.to_dict())
    return folder, cfg


def test_ablations_of_a_setpoint_run_are_refused_in_one_line(capsys, tmp_path, monkeypatch):
    (tmp_path / "r").mkdir()
    cfg = TrainConfig(mtd_action="setpoint").to_dict()
    monkeypatch.setattr(RunFolder, "load_final", lambda self: {"config": cfg})
    code, out, err = run(capsys, "evaluate", str(tmp_path / "r"), "--ablations")
    assert code == 2 and not out and len(err.strip().splitlines()) == 1
    assert "this run has mtd_action = 'setpoint'" in err


def test_resume_refuses_another_configuration_and_a_corrupt_checkpoint(capsys, tmp_path,
                                                                        calibration30):
    folder, _ = _write_run(tmp_path, calibration30)
    before = folder.config_path.read_text()
    code, _, err = run(capsys, "train", "--resume", str(folder.root), "--aggregator", "krum",
                       "--quiet")
    assert code == 2 and "another configuration" in err and "krum" in err
    folder.checkpoints.mkdir()
    (folder.checkpoints / "round_0001.pt").write_bytes(b"not a checkpoint")
    code, _, err = run(capsys, "train", "--resume", str(folder.root), "--quiet")
    assert code == 2 and "corrupt" in err
    assert folder.config_path.read_text() == before                  # nothing overwritten
    code, _, err = run(capsys, "train", "--out", str(folder.root), "--quiet")
    assert code == 2 and "already holds a run" in err


def test_train_and_evaluate_end_to_end(capsys, tmp_path):
    cfg_file = tmp_path / "small.toml"
    cfg_file.write_text('rounds = 2\nepisodes = 1\n[env]\nwarmup_steps = 30\n')
    out = tmp_path / "run"
    code, text, err = run(capsys, "train", "--config", str(cfg_file), "--out", str(out),
                          "--eval-episodes", "1", "--quiet")
    assert code == 0, err
    for f in ("config.json", "calibration.json", "metrics.jsonl", "metrics.csv", "curves.png",
              "final/model.pt", "evaluation.json"):
        assert (out / f).exists(), f
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1] and all("mean_reward" in r for r in rows)
    for r in rows:                      # counts in the mean row are the MGs' sums
        for k in ("tp", "fp", "fn", "tn", "islanding_events"):
            assert r["mean"][k] == sum(c[k] for c in r["clients"].values()), k
    assert len(list((out / "checkpoints").glob("round_*.pt"))) == 2
    code, text, _ = run(capsys, "evaluate", str(out), "--episodes", "1", "--json")
    d = json.loads(text)
    for p in ("trained", "zero", "random", "max_mtd", "eta_rule"):
        for key in ("mean_reward", "step_recall", "stealthy_burst_recall",
                    "sparse_burst_recall", "precision", "mean_fpr", "eta_q", "delta_cost_pct",
                    "shed_mwh", "islanding", "per_mg", "confusion"):
            assert key in d["policies"][p], (p, key)
        per = d["policies"][p]["per_mg"].values()
        assert d["policies"][p]["confusion"] == {k: sum(m["confusion"][k] for m in per)
                                                 for k in ("tp", "fp", "fn", "tn")}
    assert set(d["policies"]["trained"]["per_mg"]) == {"mg_1", "mg_2", "mg_3", "mg_4"}
    # the policies shared out over worker processes (3 for 6 policies: 2 rounds of 3) give
    # the numbers of one process running them in turn, and so does the command line
    from fedrl.cli.common import json_safe
    from fedrl.train.evaluate import evaluate
    final = RunFolder(out).load_final()
    here = json.dumps(json_safe(evaluate(final, episodes=1, workers=1)), sort_keys=True)
    assert json.dumps(json_safe(evaluate(final, episodes=1, workers=3)), sort_keys=True) == here
    assert json.dumps(json_safe(d), sort_keys=True) == here
    from fedrl.train.evaluate import ABLATIONS
    code, text, _ = run(capsys, "evaluate", str(out), "--episodes", "1", "--ablations")
    rows = {line.split()[0] for line in text.splitlines()[2:]}
    assert code == 0 and rows == {*d["policies"], *ABLATIONS}


def test_a_killed_run_resumes_and_matches_an_uninterrupted_one(tmp_path):
    """SIGKILL after round 2 of 4; the resumed rounds 3-4 equal an uninterrupted run's."""
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text('rounds = 4\nepisodes = 1\n[env]\nwarmup_steps = 30\n')
    env = {**os.environ, "OMP_NUM_THREADS": "1", "FLWR_TELEMETRY_ENABLED": "0"}
    cmd = [sys.executable, "-m", "fedrl.cli", "train", "--config", str(cfg_file),
           "--eval-episodes", "0", "--quiet"]
    full = tmp_path / "full"
    subprocess.run(cmd + ["--out", str(full)], env=env, check=True, timeout=600)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd + ["--out", str(killed)], env=env)
    metrics = killed / "metrics.jsonl"
    t0 = time.time()
    while time.time() - t0 < 300:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 2 and \
                (killed / "checkpoints" / "round_0002.pt").exists():
            break
        if proc.poll() is not None:
            pytest.fail("the run ended before it could be killed")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(metrics.read_text().splitlines())
    assert 2 <= done < 4
    subprocess.run([sys.executable, "-m", "fedrl.cli", "train", "--resume", str(killed),
                    "--eval-episodes", "0", "--quiet"], env=env, check=True, timeout=600)
    a = [_strip(json.loads(x)) for x in (full / "metrics.jsonl").read_text().splitlines()]
    b = [_strip(json.loads(x)) for x in metrics.read_text().splitlines()]
    assert a == b


def test_a_run_folder_records_versions_without_importing_them():
    """``config.json``'s versions come from the package metadata: importing ``opacus`` for its
    version ran its ``logging.basicConfig``, a root handler that printed every library's log
    records a second time (each line of Flower's log appeared twice)."""
    script = ("import logging, sys\n"
              "from fedrl.train.runfolder import versions\n"
              "v = versions()\n"
              "print('opacus' in sys.modules, 'cvxpy' in sys.modules,\n"
              "      len(logging.getLogger().handlers), v['opacus'] is not None,\n"
              "      v['torch'].split('+')[0] == __import__('torch').__version__.split('+')[0])\n")
    proc = fresh_python(script)
    assert proc.stdout.split() == ["False", "False", "0", "True", "True"], proc.stdout


def test_a_config_file_keeps_the_worker_default_unless_it_sets_envs(tmp_path, monkeypatch):
    """``--config`` with other options leaves ``envs`` to the machine (2 workers on 2 cores for
    an even episode count), as without a file; a file or the option that sets it wins."""
    import fedrl.cli.train as cli_train
    from fedrl.cli import build_parser

    monkeypatch.setattr(cli_train.os, "cpu_count", lambda: 2)
    parse = build_parser().parse_args
    other, pinned = tmp_path / "other.json", tmp_path / "pinned.toml"
    other.write_text('{"mtd_dist": "beta"}')
    pinned.write_text("envs = 1\n")
    cfg, _ = cli_train._config(parse(["train", "--config", str(other)]))
    assert cfg.envs == 2 and cfg.mtd_dist == "beta"
    assert cli_train._config(parse(["train", "--config", str(pinned)]))[0].envs == 1
    assert cli_train._config(parse(["train", "--config", str(other), "--envs", "1"]))[0].envs == 1
    assert cli_train._config(parse(["train"]))[0].envs == 2
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(InputError, match="a table of training options"):
        cli_train._config(parse(["train", "--config", str(listed)]))
