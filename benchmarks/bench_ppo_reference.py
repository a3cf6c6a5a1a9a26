"""Is the learner right? Our PPO (``fedrl.ppo.train_gym``, the same update and networks that
train the microgrid defenders) on Pendulum-v1, against the published PPO result there.

    python benchmarks/bench_ppo_reference.py --json benchmarks/results/bench_ppo_reference.json
           [--seeds 3] [--steps 100000]

Reference: rl-baselines3-zoo's benchmark table, PPO on Pendulum-v1 after 1e5 steps:
-172 +- 104 (mean +- std of the episode return of the trained agent). We run the zoo's tuned
hyperparameters (4 envs, 1024 steps per env per update, gamma 0.9, GAE 0.95, lr 1e-3, 10
epochs, minibatch 64, normalised observations and rewards) without its state-dependent
exploration (gSDE), and report, per seed, the mean return of the last 10 % of the training
episodes (the stochastic policy as it acts at the end) and the learning curve. It passes if
the mean over seeds lies within the reference's standard deviation.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine, write  # noqa: E402

from fedrl.ppo import train_gym  # noqa: E402

REFERENCE = {"source": "rl-baselines3-zoo benchmark, PPO, Pendulum-v1, 1e5 steps",
             "mean": -172.0, "std": 104.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100_000)
    args = ap.parse_args()
    runs = []
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        returns = train_gym("Pendulum-v1", args.steps, seed)
        tail = returns[-max(1, len(returns) // 10):]
        runs.append({"seed": seed, "episodes": len(returns),
                     "final_mean_return": float(np.mean(tail)),
                     "final_std_return": float(np.std(tail)),
                     "curve": [float(np.mean(returns[i:i + 20]))
                               for i in range(0, len(returns), 20)],
                     "wall_s": time.perf_counter() - t0,
                     "cpu_s": time.process_time() - cpu0})
        print(f"seed {seed}: last-10% mean return {runs[-1]['final_mean_return']:.1f}", flush=True)
    finals = np.array([r["final_mean_return"] for r in runs])
    mean = float(finals.mean())
    out = {"benchmark": "ppo_reference", "machine": machine(), "env": "Pendulum-v1",
           "steps": args.steps, "reference": REFERENCE, "runs": runs,
           "mean_final_return": mean, "std_final_return": float(finals.std()),
           "within_reference_std": bool(abs(mean - REFERENCE["mean"]) <= REFERENCE["std"])}
    write(args.json, out)


if __name__ == "__main__":
    main()
