"""brfed study: the paper's experiments, each one command (train or reuse runs, evaluate,
write tables and figures under ``--root``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from fedrl.cli.common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    InputError,
    check_writable,
    finite_float,
    items,
    json_safe,
    writable_folder,
)

HELP = {
    "fl-vs-local": "tab:flnofl_real and fig:detrate_quality: FL against Non-FL, cross-MG "
                   "transfer of the encoder",
    "aggregation": "tab:agg and fig:confusion: the five aggregation rules",
    "byzantine": "fig:bzt: Byzantine clients (synthetic updates; --training: real PPO "
                 "updates from training)",
    "islanding": "tab:island_real and tab:fl_improvements: islanding, FL against Non-FL",
    "detection": "FDI-detection performance per MG of the FL defender",
    "sensitivity": "fig:tornado: detection quality and recall over eight parameters",
    "privacy": "reward and recall against epsilon over sigma_DP; per-round cost of DP and "
               "of each rule",
}


def _settings(args: argparse.Namespace):
    from fedrl.studies.paper import Settings
    from fedrl.train.config import PRESETS

    presets = tuple(items(args.presets, "--presets"))
    bad = [p for p in presets if p not in PRESETS]
    if bad:
        raise InputError(f"--presets: {', '.join(bad)}; known: {', '.join(PRESETS)}")
    twice = sorted({p for p in presets if presets.count(p) > 1})
    if twice:
        raise InputError(f"--presets: {', '.join(twice)} given more than once")
    for name, v, lo in (("--seeds", args.seeds, 1), ("--rounds", args.rounds, 1),
                        ("--episodes", args.episodes, 1),
                        ("--transfer-rounds", args.transfer_rounds, 0)):
        if v < lo:
            raise InputError(f"{name} must be >= {lo}, got {v}")
    if not 0.0 <= args.transfer_init <= 1.0:
        raise InputError(f"--transfer-init must be in [0, 1], got {args.transfer_init}")
    env = {"k_steps": args.k_steps} if args.k_steps else None
    if args.k_steps is not None and args.k_steps < 4:
        raise InputError(f"--k-steps must be >= 4, got {args.k_steps}")
    return Settings(presets=presets, seeds=args.seeds, rounds=args.rounds,
                    episodes=args.episodes, transfer_rounds=args.transfer_rounds,
                    transfer_init=args.transfer_init, env=env)


def _envs(args: argparse.Namespace) -> int:
    """Env workers per training run: --envs, or the cores split between the --jobs runs."""
    from fedrl.cli.train import auto_envs

    envs = args.envs if args.envs is not None else (
        auto_envs(6) if args.jobs == 1 else max(1, (os.cpu_count() or 1) // args.jobs))
    if envs < 1:
        raise InputError(f"--envs must be >= 1, got {envs}")
    return envs


def _progress_bar(total: int, desc: str, quiet: bool):
    """A tqdm bar over ``total`` training rounds on stderr, and the store's progress callback
    that advances it (rounds) and counts evaluations and transfers in its postfix."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="round", file=sys.stderr, disable=quiet,
               dynamic_ncols=True)
    done = {"policy": 0, "transfer": 0}

    def progress(what: str, n: int) -> None:
        if what == "round":
            bar.update(n)
            return
        done[what] = done.get(what, 0) + n
        parts = [f"{done['policy']} policies evaluated"]
        if done["transfer"]:
            parts.append(f"{done['transfer']} transfers trained")
        bar.set_postfix_str(", ".join(parts), refresh=True)
    return bar, progress


def cmd_paper_study(args: argparse.Namespace) -> int:
    from fedrl.studies.paper import plan, probed_keys, run_study, transfers
    from fedrl.studies.parallel import StudyRunError, train_runs, train_transfers
    from fedrl.studies.runs import RunStore

    if args.study == "byzantine":
        if not args.training:
            from fedrl.cli.federation import cmd_study
            args.seeds = 20 if args.seeds is None else args.seeds
            return cmd_study(args)
        args.seeds = 3 if args.seeds is None else args.seeds
    s = _settings(args)
    if args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    if args.study == "byzantine" and args.json:
        check_writable(args.json, "--json")          # before the training runs, not after
    root = args.root
    writable_folder(root, "--root", create=not args.dry_run)   # a dry run makes nothing
    store = RunStore(root, envs=_envs(args))
    todo = plan(args.study, s)
    missing = [c for c in todo if not store.is_finished(c)]
    if args.dry_run:
        out = {"study": args.study, "runs": len(todo), "to_train": len(missing),
               "rounds_to_train": sum(c.rounds for c in missing),
               "configs": [{"folder": str(store.folder(c).root), "finished": c not in missing}
                           for c in todo]}
        if args.json and args.study != "byzantine":
            print(json.dumps(out))
        else:
            print(f"brfed study {args.study}: {len(todo)} runs, {len(missing)} to train "
                  f"({out['rounds_to_train']} rounds), the rest reused")
            for c in out["configs"]:
                print(f"  {'reuse' if c['finished'] else 'train'}  {c['folder']}")
        return EXIT_OK
    bar, progress = _progress_bar(sum(c.rounds for c in missing), f"study {args.study}",
                                  args.quiet)
    store.progress = progress
    store.notify = lambda msg: bar.write(f"brfed study: {msg}", file=sys.stderr)
    started = time.perf_counter()
    try:
        if args.jobs > 1:
            train_runs(store, missing, jobs=args.jobs, probed=probed_keys(args.study, s),
                       progress=progress, notify=store.notify)
            train_transfers(store, transfers(args.study, store, s), s, jobs=args.jobs,
                            progress=progress, notify=store.notify)
        payload = run_study(args.study, store, s, root, started=started)
    except StudyRunError as exc:
        bar.close()
        print(f"brfed study: a run failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        bar.close()
        print(f"brfed study: interrupted; finished rounds are checkpointed under {root}/runs "
              "and the same command resumes", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        bar.close()
    folder = os.path.join(root, args.study)
    if args.study == "byzantine" and args.json:
        with open(args.json, "w") as fh:
            json.dump(json_safe(payload), fh, indent=2)
    elif args.json:
        print(json.dumps(json_safe(payload)))
        return EXIT_OK
    for name in sorted(os.listdir(folder)):
        if name.endswith(".md"):
            with open(os.path.join(folder, name)) as fh:
                print(fh.read())
    print(f"wrote {folder} (tables as .md and .csv, figures as .png, result.json) in "
          f"{payload['wall_s']:.0f} s")
    return EXIT_OK


def _hours(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 60:.0f} min" if seconds >= 60 else f"{seconds:.0f} s"


def cmd_full_set(args: argparse.Namespace) -> int:
    """brfed study all: every study on each preset, in one store, at RESULTS.md's settings."""
    from fedrl.studies.full import (
        SECONDS_PER_ROUND,
        estimate_s,
        full_set,
        pending_transfers,
        runs_of,
    )
    from fedrl.studies.runs import RunStore

    s = _settings(args)
    for name, v in (("--byzantine-rounds", args.byzantine_rounds),
                    ("--byzantine-episodes", args.byzantine_episodes), ("--jobs", args.jobs)):
        if v < 1:
            raise InputError(f"{name} must be >= 1, got {v}")
    root = args.root
    writable_folder(root, "--root", create=not args.dry_run)
    store = RunStore(root, envs=_envs(args))
    parts = full_set(s, byzantine_rounds=args.byzantine_rounds,
                     byzantine_episodes=args.byzantine_episodes)
    runs = runs_of(parts)
    missing = [c for c in runs if not store.is_finished(c)]
    if not args.dry_run:
        return _run_full_set(args, s, store, parts, runs, missing)
    transfer_rounds = pending_transfers(store, parts)
    k_steps = (s.env or {}).get("k_steps", 48)
    estimate = estimate_s(missing, transfer_rounds, k_steps=k_steps)
    seen: set[str] = set()
    rows = []
    for p in parts:
        mine = runs_of([p])
        new = [c for c in mine if c.key() not in seen]
        seen.update(c.key() for c in new)
        rows.append({"study": p.study, "preset": p.preset,
                     "folder": os.path.join(root, p.preset, p.study), "runs": len(mine),
                     "new": len(new), "to_train": sum(not store.is_finished(c) for c in new)})
    out = {"parts": rows, "runs": len(runs), "to_train": len(missing),
           "rounds_to_train": sum(c.rounds for c in missing),
           "transfer_rounds_to_train": transfer_rounds, "estimated_training_s": estimate,
           "seconds_per_round": {p: SECONDS_PER_ROUND[p] * k_steps / 48 for p in s.presets}}
    if args.json:
        print(json.dumps(out))
        return EXIT_OK
    reused = len(runs) - len(missing)
    print(f"brfed study all: {len(parts)} studies on {', '.join(s.presets)}, {len(runs)} "
          f"training runs, {len(missing)} to train ({out['rounds_to_train']} rounds)"
          + (f", {reused} finished" if reused else ""))
    print(f"  {'study':<24} {'runs':>4} {'new':>4} {'train':>5}  output")
    for r in rows:
        print(f"  {r['study'] + ' ' + r['preset']:<24} {r['runs']:>4} {r['new']:>4} "
              f"{r['to_train']:>5}  {r['folder']}")
    print(f"  {'byzantine synthetic':<24} {0:>4} {0:>4} {0:>5}  "
          f"{os.path.join(root, 'byzantine-synthetic')}")
    print("  (new: the runs no earlier study of the set needs; train: those of them not "
          "finished)")
    tr = ", ".join(f"{n} on {p}" for p, n in transfer_rounds.items() if n)
    print(f"head-training rounds of the cross-MG transfers to make: {tr or 'none'}")
    per = ", ".join(f"{v:.3g} s a round on {k}" for k, v in out["seconds_per_round"].items())
    print(f"estimated training time: about {_hours(estimate)} on 2 idle cores ({per}: "
          "benchmarks/bench_train.py's speed at 48 steps an episode"
          + (f", scaled to {k_steps}" if k_steps != 48 else "") + "; the evaluations come on top)")
    return EXIT_OK


def _run_full_set(args: argparse.Namespace, s, store, parts: list, runs: list,
                  missing: list) -> int:
    """The set itself: per preset (its runs and transfers first with --jobs), each study,
    then the synthetic Byzantine study; ROOT/all.json logs every part as it ends
    (:class:`fedrl.studies.ledger.SetLedger`)."""
    from fedrl.studies.ledger import SetLedger

    bar, progress = _progress_bar(sum(c.rounds for c in missing), "study all", args.quiet)
    store.notify = lambda msg: bar.write(f"brfed study: {msg}", file=sys.stderr)
    settings = {"presets": list(s.presets), "seeds": s.seeds, "rounds": s.rounds,
                "episodes": s.episodes, "transfer_rounds": s.transfer_rounds,
                "transfer_init": s.transfer_init, "byzantine_rounds": args.byzantine_rounds,
                "byzantine_episodes": args.byzantine_episodes, "env": s.env or {}}
    # one log per set of settings: a resumed set adds its invocation to its earlier ones
    ledger = SetLedger(store, settings, jobs=args.jobs, envs=store.envs, runs=len(runs),
                       to_train=len(missing))

    def progress_and_beat(what: str, n: int) -> None:
        progress(what, n)
        ledger.beat()

    store.progress = progress_and_beat
    with ledger:
        return _full_set_parts(args, s, store, parts, bar, ledger, progress_and_beat)


def _full_set_parts(args: argparse.Namespace, s, store, parts: list, bar, ledger,
                    progress) -> int:
    """:func:`_run_full_set`'s parts in order, each logged in ``ledger`` as it ends;
    ``progress`` advances ``bar`` and refreshes the ledger as rounds finish."""
    from fedrl.studies import byzantine_study, plot_byzantine
    from fedrl.studies.full import probed_of, runs_of
    from fedrl.studies.paper import run_study, transfers
    from fedrl.studies.parallel import StudyRunError, train_runs, train_transfers
    from fedrl.train.runfolder import atomic_write_text

    root = args.root
    current = "the first study"
    try:
        for preset in s.presets:
            here = [p for p in parts if p.preset == preset]
            if args.jobs > 1:
                current = f"the {preset} training runs"
                t0 = time.perf_counter()
                train_runs(store, [c for c in runs_of(here) if not store.is_finished(c)],
                           jobs=args.jobs, probed=probed_of(here), progress=progress,
                           notify=store.notify)
                fl = [p for p in here if p.study == "fl-vs-local"]
                if fl:
                    current = f"the {preset} cross-MG transfers"
                    train_transfers(store, transfers("fl-vs-local", store, fl[0].settings),
                                    fl[0].settings, jobs=args.jobs, progress=progress,
                                    notify=store.notify)
                ledger.record(f"train {preset}", t0)
            for part in here:
                current = part.name
                t0 = time.perf_counter()
                out = os.path.join(root, preset)
                run_study(part.study, store, part.settings, out, started=t0)
                ledger.record(part.name, t0, os.path.join(out, part.study))
                bar.write(f"brfed study all: {part.name} done, "
                          f"{os.path.join(out, part.study)}", file=sys.stderr)
        current = "the synthetic Byzantine study"
        t0 = time.perf_counter()
        folder = Path(root) / "byzantine-synthetic"
        folder.mkdir(parents=True, exist_ok=True)
        synthetic = byzantine_study()
        synthetic["plot"] = str(plot_byzantine(synthetic, folder / "result.png"))
        atomic_write_text(folder / "result.json", json.dumps(json_safe(synthetic), indent=2))
        ledger.record("byzantine synthetic", t0, str(folder))
    except KeyboardInterrupt:
        bar.close()
        ledger.save(f"interrupted in {current}")
        print(f"brfed study all: interrupted in {current}; finished rounds are checkpointed "
              f"under {root}/runs and the same command resumes", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:     # a run or a study failed: log it, keep what finished
        bar.close()
        why = str(exc) if isinstance(exc, StudyRunError) else f"{type(exc).__name__}: {exc}"
        ledger.save(f"failed in {current}: {why}")
        print(f"brfed study all: {current} failed: {why}; the finished runs are kept and the "
              f"same command resumes (log in {ledger.path})", file=sys.stderr)
        return EXIT_FAILED
    else:       # outside the handlers: a Ctrl-C held back by this write cannot unwrite it
        ledger.save("finished")
    finally:
        bar.close()
    if args.json:
        print(json.dumps(ledger.entry))
        return EXIT_OK
    studies = sum(not ph["phase"].startswith("train ") for ph in ledger.entry["phases"])
    n_runs, n_trained = ledger.entry["runs"], ledger.entry["to_train"]
    print(f"brfed study all: {studies} studies in {_hours(ledger.entry['wall_s'])} "
          f"({n_trained} runs trained, {n_runs - n_trained} reused); {ledger.path}:")
    for ph in ledger.entry["phases"]:
        print(f"  {ph['phase']:<28} {_hours(ph['wall_s']):>8}  {ph['folder'] or ''}")
    return EXIT_OK


def _common(p: argparse.ArgumentParser, byzantine: bool = False, whole: bool = False) -> None:
    p.add_argument("--presets", default="ieee30,ieee118",
                   help="comma-separated clusters (ieee30,ieee118)")
    if byzantine:
        p.add_argument("--seeds", type=int, default=None,
                       help="training seeds 0..N-1 with --training (3); repetitions of the "
                            "synthetic study without it (20)")
    else:
        p.add_argument("--seeds", type=int, default=3, help="training seeds 0..N-1 (3)")
    p.add_argument("--rounds", type=int, default=100, help="rounds per training run (100)")
    p.add_argument("--episodes", type=int, default=10,
                   help="held-out evaluation episodes per run (10)")
    p.add_argument("--transfer-rounds", type=int, default=10, dest="transfer_rounds",
                   help="fl-vs-local: head-training rounds of the cross-MG transfer "
                        f"({5 if whole else 10}{', as in RESULTS.md' if whole else ''}; 0 "
                        "skips it)")
    p.add_argument("--transfer-init", type=finite_float, default=0.5, dest="transfer_init",
                   help="fl-vs-local: the MTD amplitude in [0, 1] the transfer's fresh head "
                        "starts at (0.5; at 1 a head detects at the ceiling whatever encoder "
                        "it reads)")
    p.add_argument("--k-steps", type=int, default=None, dest="k_steps",
                   help="steps per episode (the paper's 48; smaller only to try a study "
                        "quickly)")
    p.add_argument("--root", default="studies",
                   help="where runs (ROOT/runs) and study outputs (ROOT/PRESET/STUDY, "
                        "ROOT/all.json) go (studies)" if whole else
                        "where runs (ROOT/runs) and study outputs (ROOT/STUDY) go (studies)")
    p.add_argument("--envs", type=int, default=None,
                   help="worker processes per training run (with --jobs 1: 2 on 2+ cores; "
                        "else the cores divided by --jobs)")
    p.add_argument("--jobs", type=int, default=1,
                   help="training runs side by side, each in its own process (1): a "
                        "preset's unfinished runs of every study, then its cross-MG "
                        "transfers, are made first, N at a time, then its studies evaluate "
                        "them (serially)" if whole else
                        "training runs side by side, each in its own process (1): the "
                        "study's unfinished runs, then fl-vs-local's cross-MG transfers, are "
                        "made first, N at a time, then the study evaluates them (serially)")
    p.add_argument("--dry-run", action="store_true", dest="dry_run",
                   help="count each study's runs, those still to train, and estimate the "
                        "training time; train nothing" if whole else
                        "list the runs the study needs and which are already finished")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_parsers(sub) -> None:
    st = sub.add_parser(
        "study", help="the paper's experiments: train or reuse runs, evaluate, write tables",
        description="The paper's tables and figures, one command each. A study trains the "
                    "runs it needs (or reuses finished ones: runs are stored by a hash of "
                    "their configuration under ROOT/runs and shared by every study), "
                    "evaluates them on held-out episodes and writes ROOT/STUDY/ with CSV and "
                    "markdown tables (ours as mean +- std over seeds, the paper's numbers in "
                    "brackets), PNG figures and result.json. Interrupted studies resume from "
                    "the last finished round of each run.",
        epilog="Example: brfed study fl-vs-local --presets ieee30 --seeds 3. Each run takes "
               "about 4 minutes on ieee30 and 6 on ieee118 on 2 idle cores; --dry-run shows how "
               "many a study needs; --jobs N trains N of them side by side.")
    st_sub = st.add_subparsers(dest="study", metavar="STUDY", required=True)
    for name, text in HELP.items():
        p = st_sub.add_parser(name, help=text, description=text + ".")
        if name == "byzantine":
            p.description = (
                "fig:bzt. With --training: Byzantine clients inside real training runs (one "
                "attacker, the last MG, per attack scaled, gaussian, sign_flip, label_flip); "
                "every round every rule aggregates the very uploads the server received, "
                "giving each attack's deviation and each rule's error against the honest "
                "mean on real PPO encoder updates, and the attacker's effect on the trained "
                "defender per rule. Without --training: the synthetic study (honest updates "
                "around a common mean, each attack in turn, --dim, --clients, --byzantine, "
                "--spread, --seed, --plot).")
            _common(p, byzantine=True)
            p.add_argument("--training", action="store_true",
                           help="real PPO encoder updates from training runs")
            from fedrl.cli.federation import add_synthetic_byzantine_options
            add_synthetic_byzantine_options(p)
        else:
            _common(p)
            p.add_argument("--json", action="store_true", help="print result.json's content")
        p.set_defaults(func=cmd_paper_study)
    full = st_sub.add_parser(
        "all", help="the whole set: every study above on each preset, as RESULTS.md ran them",
        description="Every study on each preset in one store, at the settings of RESULTS.md "
                    "(transfer 5 rounds; the Byzantine training 20 rounds and 6 evaluation "
                    "episodes), then the synthetic Byzantine study: on each preset in turn "
                    "(ieee30 first) fl-vs-local, islanding, detection, aggregation, byzantine "
                    "--training, privacy, sensitivity. Each writes ROOT/PRESET/STUDY/; "
                    "ROOT/all.json logs each part's wall time as it ends, over every "
                    "invocation. Runs shared by several studies are trained once; an "
                    "interrupted or failed set resumes where it stopped.",
        epilog="Example: brfed study all --dry-run (the runs and an estimate of the training "
               "time), then brfed study all --root studies. From an empty store the whole set "
               "is 72 runs a preset (33 of 100 rounds, 39 of 20): on 2 idle cores about 2.9 h "
               "of ieee30 and 4.4 h of ieee118 training, the evaluations on top.")
    _common(full, whole=True)
    full.set_defaults(transfer_rounds=5)
    full.add_argument("--byzantine-rounds", type=int, default=20, dest="byzantine_rounds",
                      help="rounds of the Byzantine study's training runs (20)")
    full.add_argument("--byzantine-episodes", type=int, default=6, dest="byzantine_episodes",
                      help="held-out evaluation episodes of the Byzantine study's runs (6)")
    full.add_argument("--json", action="store_true",
                      help="print the plan (with --dry-run) or this invocation's log as JSON")
    full.set_defaults(func=cmd_full_set)
