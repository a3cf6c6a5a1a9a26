"""Where does the trained defender gain or lose against always-maximal MTD? The default
configuration's runs (the very runs of ``bench_train.py``), each evaluated with its mean action
taken apart (``brfed evaluate --ablations``) on the same held-out episodes.

    python benchmarks/bench_ablations.py --root DIR
           --json benchmarks/results/evaluate_ablations.json
           [--preset ieee30] [--seeds 3] [--rounds 100] [--episodes 20]

The runs come from a study store (``brfed study --root DIR``, or ``bench_train.py --root DIR``):
finished runs are reused, missing ones trained there (about 4 minutes each on 2 idle cores);
the evaluations are cached beside them. Written: per seed the whole evaluation (every policy,
per MG), and ``paired``: each trained variant's mean reward and stealthy burst recall minus
``max_mtd``'s per seed, their mean, its islanded fraction and its stealthy bursts missed
(those during an islanding among them), the figures of the README's table.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine, write  # noqa: E402


def paired(evals: list[dict], variants: tuple[str, ...]) -> dict:
    """Each trained variant against ``max_mtd`` on the same episodes, per seed and mean."""
    out = {}
    for name in variants:
        rows = {}
        for key in ("mean_reward", "stealthy_burst_recall"):
            diff = [e[name][key] - e["max_mtd"][key] for e in evals]
            rows[key] = {"per_seed": diff, "mean": float(np.mean(diff))}
        rows["islanded_fraction"] = float(np.mean([e[name]["islanded_fraction"]
                                                   for e in evals]))
        for key in ("stealthy_bursts", "stealthy_bursts_missed",
                    "stealthy_bursts_missed_islanded"):
            rows[key] = [e[name][key] for e in evals]
        out[name] = rows
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True,
                    help="the study store holding (or to train) the default runs")
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--preset", default="ieee30", choices=("ieee30", "ieee118"))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=20, help="held-out episodes per run")
    args = ap.parse_args()

    from fedrl.cli.common import json_safe
    from fedrl.cli.train import auto_envs
    from fedrl.studies.runs import RunStore
    from fedrl.train.config import TrainConfig
    from fedrl.train.evaluate import BASELINES, TRAINED_VARIANTS

    store = RunStore(args.root, envs=auto_envs(TrainConfig().episodes))
    runs = []
    for seed in range(args.seeds):
        print(f"{args.preset} seed {seed} ...", flush=True)
        run = store.run(TrainConfig(preset=args.preset, seed=seed, rounds=args.rounds))
        ev = store.evaluation(run, episodes=args.episodes, baselines=BASELINES,
                              trained=TRAINED_VARIANTS)
        runs.append({"seed": seed, "run": run.folder.root.name, "evaluation": ev})
    out = {"benchmark": "ablations", "machine": machine(), "preset": args.preset,
           "rounds": args.rounds, "episodes": args.episodes,
           "command": "brfed evaluate RUN --episodes N --ablations (through the study store)",
           "paired": paired([r["evaluation"]["policies"] for r in runs], TRAINED_VARIANTS),
           "runs": runs}
    write(args.json, json_safe(out))       # NaN (a figure with nothing to count) as null
    for name, row in out["paired"].items():
        r, c = row["mean_reward"], row["stealthy_burst_recall"]
        seeds = ", ".join(f"{x:+.3f}" for x in r["per_seed"])
        print(f"{name:>18}: reward {r['mean']:+.3f} ({seeds}),"
              f" stealthy burst recall {c['mean']:+.4f}, islanded {row['islanded_fraction']:.3f},"
              f" missed {row['stealthy_bursts_missed']} of {row['stealthy_bursts']}"
              f" (islanded {row['stealthy_bursts_missed_islanded']})")


if __name__ == "__main__":
    main()
