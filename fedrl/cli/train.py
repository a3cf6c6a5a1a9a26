"""brfed train and brfed evaluate: training the defender, and judging it against the baselines."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from fedrl.cli.common import (
    EXIT_INTERRUPTED,
    EXIT_OK,
    InputError,
    calibrate_with_progress,
    check_writable,
    emit,
    finite_float,
    json_safe,
    seed,
)

# the options that make a run (None: the configuration's default, or the resumed run's)
RUN_OPTIONS = ("preset", "mode", "rounds", "episodes", "aggregator", "byzantine", "byz_attack",
               "byz_start", "dp_sigma", "dp_clip", "dp_delta", "seed", "critic", "beta", "ties")
SPEED_OPTIONS = ("envs",)


def _config(args: argparse.Namespace):
    from fedrl.train.config import ConfigError, TrainConfig

    given = {k: getattr(args, k) for k in RUN_OPTIONS + SPEED_OPTIONS
             if getattr(args, k) is not None}
    if given.get("byz_attack") == "sign":
        given["byz_attack"] = "sign_flip"
    try:
        base = TrainConfig.read_fields(args.config) if args.config else {}
    except (OSError, ValueError) as exc:         # ConfigError included: not a table
        raise InputError(f"--config {args.config}: {exc}") from None
    try:
        cfg = TrainConfig.from_dict({**base, **given})
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"--config {args.config}: {exc}") from None
    for option in ("byz_attack", "byz_start"):       # would be ignored without a word
        if option in given and cfg.byzantine == 0:
            raise InputError(f"--{option.replace('_', '-')} needs --byzantine K (K >= 1 "
                             "Byzantine clients); without it no client attacks")
    if "envs" not in given and "envs" not in base:     # a --config file may set it, or not
        cfg.envs = auto_envs(cfg.episodes)
    return cfg, given


def auto_envs(episodes: int) -> int:
    """Worker processes when none are asked for: 2 on a machine of 2 cores or more when they
    split the round's episodes evenly (measured: a round's rollouts in 1.8 s over two, 3.0-3.2 s
    in one process), else 1."""
    return 2 if (os.cpu_count() or 1) >= 2 and episodes % 2 == 0 else 1


def _resume(args: argparse.Namespace, given: dict):
    from fedrl.train.config import ConfigError, TrainConfig
    from fedrl.train.runfolder import RunFolder, RunFolderError

    run = RunFolder(args.resume)
    try:
        stored = run.read_config()["train"]
        cfg = TrainConfig.from_dict(stored)
    except (RunFolderError, ConfigError, KeyError, TypeError) as exc:
        raise InputError(f"--resume {args.resume}: {exc}") from None
    clash = {k: (v, stored.get(k)) for k, v in given.items()
             if k in RUN_OPTIONS and stored.get(k) != v}
    if clash:
        what = ", ".join(f"--{k.replace('_', '-')} {a!r} (the run has {b!r})"
                         for k, (a, b) in clash.items())
        raise InputError(f"--resume {args.resume} is a run of another configuration: {what}")
    if "envs" in given:
        cfg.envs = given["envs"]
        cfg.validate()
    return run, cfg


def _bar_text(row: dict) -> str:
    m = row["mean"]
    eps = row.get("epsilon")
    text = (f"R {row['mean_reward']:.1f} stl {m['stealthy_burst_recall']:.2f} "
            f"FPR {m['fpr']:.3f}")
    return text + (f" eps {eps:.3g}" if eps is not None else "")


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fedrl.train.runfolder import RunFolder, RunFolderError

    cfg, given = _config(args)
    flower = args.engine == "flower"
    if flower:
        from fedrl.flower import FLOWER_HINT, flwr_available
        if not flwr_available():
            raise InputError(FLOWER_HINT)
        if given.get("ties") == "coupled":
            raise InputError("--engine flower runs --ties scheduled (each MG steps its own "
                             "microgrid against the published tie schedule)")
        if cfg.mode != "fl" or cfg.critic != "private":
            raise InputError("--engine flower runs --mode fl with the private critic")
        cfg.ties = "scheduled"
        cfg.validate()
    if args.resume and args.out:
        raise InputError("--resume continues a run in its own folder: do not also pass --out")
    if args.eval_episodes is not None and args.eval_episodes < 0:
        raise InputError("--eval-episodes must be >= 0")
    writer = None
    if args.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise InputError("--tensorboard needs TensorBoard: pip install "
                             "'brfedmappo[tensorboard]'") from None
    if args.resume:
        run, cfg = _resume(args, given)
        try:
            latest = run.latest_checkpoint()
        except RunFolderError as exc:
            raise InputError(str(exc)) from None
        engine = "flower" if latest is not None and latest[1].get("engine") == "flower" \
            else "inprocess"
        if latest is not None and engine != args.engine:
            raise InputError(f"--resume {run.root}: the run was trained with --engine "
                             f"{engine}; resume it with the same engine")
        cal_path = run.root / "calibration.json"
        if not cal_path.exists():
            raise InputError(f"--resume {run.root}: calibration.json is missing")
        calibration = json.loads(cal_path.read_text())
    else:
        out = args.out or f"runs/{cfg.preset}-{cfg.mode}-seed{cfg.seed}-" \
                          f"{time.strftime('%Y%m%d-%H%M%S')}"
        run = RunFolder(out)
        try:
            run.check_fresh()
        except RunFolderError as exc:
            raise InputError(str(exc)) from None
        latest = None
        from fedrl.env import make_env
        env = make_env(cfg.preset, seed=cfg.seed, **cfg.env,
                       **({"ties": "scheduled"} if cfg.ties == "scheduled" else {}))
        calibrate_with_progress(env, quiet=args.quiet)
        calibration = env.calibration_state()
        (run.root / "calibration.json").write_text(json.dumps(calibration))
        run.write_config(cfg.to_dict(), {"command": sys.argv[1:]})
    if flower:
        return _train_flower(args, cfg, run, calibration, resume=latest is not None)
    from fedrl.train.loop import Trainer

    trainer = Trainer(cfg, run, calibration=calibration)
    start = 0
    if latest is not None:
        start, state = latest
        trainer.load_state_dict(state)
        run.truncate_metrics(start)
    if args.tensorboard:
        writer = SummaryWriter(str(run.root / "tensorboard"))
    bar = tqdm(total=cfg.rounds, initial=start, desc=f"training {cfg.preset} {cfg.mode}",
               unit="round", file=sys.stderr, disable=args.quiet, dynamic_ncols=True)

    def on_round(row: dict) -> None:
        bar.set_postfix_str(_bar_text(row), refresh=False)
        bar.update(1)
        if writer is not None:
            r = row["round"]
            writer.add_scalar("reward/mean_episodic", row["mean_reward"], r)
            for key in ("stealthy_burst_recall", "sparse_burst_recall", "fpr", "eta_q"):
                writer.add_scalar(f"detection/{key}", row["mean"][key], r)
            if row.get("epsilon") is not None:
                writer.add_scalar("privacy/epsilon", row["epsilon"], r)
    trainer.on_round = on_round
    try:
        trainer.train()
    except KeyboardInterrupt:
        bar.close()
        trainer.close()
        done = trainer.rounds_done
        print(f"brfed train: interrupted; {done} of {cfg.rounds} rounds are checkpointed in "
              f"{run.root}. Continue with: brfed train --resume {run.root}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    trainer.close()
    return _finish(args, cfg, run)


def _train_flower(args: argparse.Namespace, cfg, run, calibration: dict, resume: bool) -> int:
    """The run on Flower's simulation engine (one virtual SuperNode per MG; ``resume``: from
    the run's last checkpoint), then the same curves and evaluation as the in-process
    engine."""
    from tqdm import tqdm

    from fedrl.flower.simulation import train_flower

    start = len(run.read_metrics()) if resume else 0
    bar = tqdm(total=cfg.rounds, initial=start, desc=f"training {cfg.preset} on Flower",
               unit="round", file=sys.stderr, disable=args.quiet, dynamic_ncols=True)

    def on_round(row: dict) -> None:
        if row.get("mean"):
            bar.set_postfix_str(_bar_text(row), refresh=False)
        bar.update(1)
    try:
        train_flower(cfg, run, calibration=calibration, on_round=on_round, resume=resume)
    except KeyboardInterrupt:
        bar.close()
        print(f"brfed train: interrupted; the finished rounds are checkpointed in {run.root}. "
              f"Continue with: brfed train --engine flower --resume {run.root}",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except RuntimeError as exc:
        raise InputError(f"--engine flower: {exc}") from None
    finally:
        bar.close()
    return _finish(args, cfg, run)


def _finish(args: argparse.Namespace, cfg, run) -> int:
    """Curves, the final evaluation and the report of a finished run."""
    from fedrl.plots import plot_training_curves
    rows = run.read_metrics()
    plot_training_curves(rows, run.root / "curves.png",
                         f"{cfg.preset}, mode {cfg.mode}, {cfg.aggregator}, seed {cfg.seed}")
    n_eval = 10 if args.eval_episodes is None else args.eval_episodes
    result = None
    if n_eval:
        result = _evaluate(run, n_eval, None, quiet=args.quiet, workers=cfg.envs)
        (run.root / "evaluation.json").write_text(json.dumps(json_safe(result), indent=2))
    if args.json:
        emit({"run": str(run.root), "rounds": len(rows), "metrics": rows[-1] if rows else None,
              "evaluation": result})
        return EXIT_OK
    print(f"trained {cfg.rounds} rounds in {run.root} (metrics.jsonl, curves.png, "
          f"final/model.pt)")
    if result is not None:
        _print_evaluation(result)
        print(f"evaluation written to {run.root / 'evaluation.json'}")
    return EXIT_OK


def _evaluate(run, episodes: int, seed: int | None, quiet: bool,
              workers: int | None = None, ablations: bool = False) -> dict:
    """The run's evaluation against the baselines (and the ablations of its mean action);
    ``workers`` processes evaluate a policy each at a time (the same numbers as one; default
    one per core this process may use)."""
    from tqdm import tqdm

    from fedrl.train.evaluate import ABLATIONS, BASELINES, EVAL_SEED, check_variants, evaluate
    from fedrl.train.runfolder import RunFolderError

    try:
        final = run.load_final()
        trained = check_variants(final["config"], ("trained", "trained_sampled")
                                 + (ABLATIONS if ablations else ()))
    except (RunFolderError, ValueError) as exc:    # ValueError: --ablations of this run
        raise InputError(str(exc)) from None
    with tqdm(total=len(trained) + len(BASELINES), desc="evaluating", unit="policy",
              file=sys.stderr, disable=quiet, leave=False) as bar:
        return evaluate(final, episodes=episodes, seed=EVAL_SEED if seed is None else seed,
                        progress=lambda name: bar.update(1), trained=trained,
                        workers=len(os.sched_getaffinity(0)) if workers is None else workers)


def _print_evaluation(result: dict) -> None:
    print(f"{result['preset']} ({result['mode']}), {result['episodes']} held-out episodes "
          f"from seed {result['seed']}, mean over the microgrids:")
    w = max(10, *(len(name) for name in result["policies"]))
    head = (f"{'policy':>{w}} {'reward':>8} {'recall':>7} {'stl.bur':>8} {'spr.bur':>8} "
            f"{'prec.':>6} {'FPR':>6} {'eta_q':>6} {'dC %':>6} {'shed MWh':>9} {'islanded':>9}")
    print(head)
    for name, p in result["policies"].items():
        print(f"{name:>{w}} {p['mean_reward']:>8.3f} {p['step_recall']:>7.3f} "
              f"{p['stealthy_burst_recall']:>8.3f} {p['sparse_burst_recall']:>8.3f} "
              f"{p['precision']:>6.3f} {p['mean_fpr']:>6.3f} {p['eta_q']:>6.3f} "
              f"{p['delta_cost_pct']:>6.1f} {p['shed_mwh']:>9.2f} "
              f"{p['islanded_fraction']:>9.2f}")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from fedrl.train.runfolder import RunFolder

    if args.episodes < 1:
        raise InputError("--episodes must be >= 1")
    if args.plot:
        check_writable(args.plot, "--plot")
    run = RunFolder(args.run)
    if not run.root.is_dir():
        raise InputError(f"{args.run} is not a run folder")
    result = _evaluate(run, args.episodes, args.seed, quiet=args.json, ablations=args.ablations)
    if args.plot:
        from fedrl.plots import plot_evaluation
        result["plot"] = str(plot_evaluation(result, args.plot))
    if args.json:
        emit(result)
        return EXIT_OK
    _print_evaluation(result)
    if args.plot:
        print(f"wrote {result['plot']}")
    return EXIT_OK


def add_parsers(sub) -> None:
    tr = sub.add_parser(
        "train", help="train the defender: federated MAPPO (Algorithm 1)",
        description="Train every microgrid's defender: a shared encoder federated across the "
                    "microgrids and private actor and critic heads, PPO on each MG's own "
                    "transitions, the server aggregating the encoder updates with a "
                    "Byzantine-resilient rule (Algorithm 1 of the paper). Writes a run folder "
                    "(config.json, calibration.json, metrics.jsonl and .csv, checkpoints/ after "
                    "every round, final/model.pt, curves.png) and ends with the evaluation of "
                    "the trained policy against the baselines on held-out episodes.",
        epilog="The defaults are the paper's: ieee30, 100 rounds, reward-weighted aggregation, "
               "6 episodes of 48 steps per round (about 5 minutes on an idle 2-core machine, "
               "2 worker processes). Example: "
               "brfed train --rounds 20 --out runs/try. Ctrl-C stops after writing nothing "
               "more than the last finished round's checkpoint; --resume continues it. A run "
               "is a function of its configuration and seed: resumed, or with more --envs, "
               "it gives the same numbers.")
    tr.add_argument("--preset", choices=("ieee30", "ieee118"), default=None,
                    help="the cluster (ieee30)")
    tr.add_argument("--mode", choices=("fl", "local", "central"), default=None,
                    help="fl: federated encoder (default); local: each MG its own encoder, no "
                         "federation (the paper's Non-FL); central: one encoder trained on "
                         "every MG's data (an upper bound that gives up privacy)")
    tr.add_argument("--rounds", type=int, default=None, help="federation rounds R (100)")
    tr.add_argument("--episodes", type=int, default=None,
                    help="episodes per round E_ep (6), each K = 48 steps")
    tr.add_argument("--aggregator", default=None,
                    choices=("fedavg", "median", "trimmed_mean", "krum", "reward_weighted"),
                    help="the server's rule (reward_weighted)")
    tr.add_argument("--beta", type=finite_float, default=None,
                    help="trim ratio of trimmed_mean and reward_weighted (0.25)")
    tr.add_argument("--byzantine", type=int, default=None,
                    help="Byzantine clients, the last MGs (0)")
    tr.add_argument("--byz-attack", default=None, dest="byz_attack",
                    choices=("scaled", "gaussian", "sign", "sign_flip", "alie", "ipm",
                             "score_lying", "label_flip"),
                    help="their attack (scaled; sign is sign_flip)")
    tr.add_argument("--byz-start", type=int, default=None, dest="byz_start",
                    help="the first round they attack in (0)")
    tr.add_argument("--dp-sigma", type=finite_float, default=None, dest="dp_sigma",
                    help="DP noise std of eq:dp_clip on every upload (0: off; the paper's "
                         "0.01)")
    tr.add_argument("--dp-clip", type=finite_float, default=None, dest="dp_clip",
                    help="DP clipping norm C (0.5)")
    tr.add_argument("--dp-delta", type=finite_float, default=None, dest="dp_delta",
                    help="delta of the reported epsilon (1e-5)")
    tr.add_argument("--critic", choices=("private", "central"), default=None,
                    help="private: each MG's critic reads its own embedding (the paper's, "
                         "default); central: MAPPO's centralised critic over every MG's "
                         "observation (not structurally private)")
    tr.add_argument("--seed", type=seed, default=None, help="the run's seed (0)")
    tr.add_argument("--ties", choices=("coupled", "scheduled"), default=None,
                    help="coupled: the MGs' tie requests meet every step (default); scheduled: "
                         "each MG against the tie schedule published for the round (what "
                         "--engine flower runs)")
    tr.add_argument("--engine", choices=("inprocess", "flower"), default="inprocess",
                    help="inprocess: every MG in this process (default); flower: one Flower "
                         "SuperNode per MG on Flower's simulation engine (needs the flower "
                         "extra, Python >= 3.11; --mode fl, --ties scheduled)")
    tr.add_argument("--envs", type=int, default=None,
                    help="worker processes, each with a copy of the environment: they run a "
                         "round's episodes (choosing the actions themselves), then share out the "
                         "clients' PPO updates, and evaluate the policies at the end (default: 2 "
                         "when the machine has 2 cores or more and --episodes is even, else 1); "
                         "--episodes must be a multiple. The numbers do not depend on it")
    tr.add_argument("--config", metavar="FILE",
                    help="a TOML or JSON file of training options (command-line options win)")
    tr.add_argument("--out", metavar="DIR",
                    help="the run folder (default runs/PRESET-MODE-seedS-DATE); never "
                         "overwritten")
    tr.add_argument("--resume", metavar="DIR",
                    help="continue the run in DIR from its last finished round")
    tr.add_argument("--eval-episodes", type=int, default=None, dest="eval_episodes",
                    help="held-out episodes of the final evaluation (10; 0 skips it)")
    tr.add_argument("--tensorboard", action="store_true",
                    help="also write TensorBoard event files (needs the tensorboard extra)")
    tr.add_argument("--quiet", action="store_true", help="no progress bars")
    tr.add_argument("--json", action="store_true",
                    help="print one JSON object (the run folder, the last round's metrics, "
                         "the evaluation)")
    tr.set_defaults(func=cmd_train)

    ev = sub.add_parser(
        "evaluate", help="evaluate a trained run against the baselines",
        description="Run the trained defender (its mean action) and the scripted baselines "
                    "(zero: no MTD; random; max_mtd: every D-FACTS device at +-20 % every "
                    "step; eta_rule: MTD and islanding while the anomaly score is high) on "
                    "the same held-out episodes: per-MG detection metrics, cost increment, "
                    "shed energy and islanding statistics.")
    ev.add_argument("run", metavar="RUN", help="a run folder written by brfed train")
    ev.add_argument("--episodes", type=int, default=10, help="held-out episodes (10)")
    ev.add_argument("--seed", type=seed, default=None,
                    help="the first held-out episode seed (default 1000003, never used in "
                         "training)")
    ev.add_argument("--plot", metavar="PNG", help="bar charts of the policies side by side")
    ev.add_argument("--ablations", action="store_true",
                    help="also evaluate three ablations of the deployed (mean-action) policy "
                         "on the same episodes and D-FACTS directions, to show where it gains "
                         "or loses against max_mtd: trained_full_mtd (every D-FACTS amplitude "
                         "at 1, the rest as learned), trained_no_island (never asks to "
                         "island), trained_mtd_only (the learned amplitude; no battery, tie or "
                         "islanding request). Nine policies instead of six; needs a run with "
                         "mtd_action = amplitude (the default)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(func=cmd_evaluate)
