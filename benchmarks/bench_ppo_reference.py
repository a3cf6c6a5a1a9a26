"""Is the learner right? Our PPO (``fedrl.ppo.train_gym``, the same update and networks that
train the microgrid defenders) on Pendulum-v1, against Stable-Baselines3's PPO run here on the
same task, seeds and settings, and beside the published result.

    python benchmarks/bench_ppo_reference.py --json benchmarks/results/bench_ppo_reference.json
           [--seeds 5] [--steps 100000]

Settings: rl-baselines3-zoo's tuned PPO for Pendulum-v1 (4 envs, 1024 steps per env per
update, gamma 0.9, GAE 0.95, lr 1e-3, 10 epochs, minibatch 64, clip 0.2, no entropy bonus),
with observations and rewards normalised. Three learners per seed, interleaved:

* ``ours``: ``train_gym`` (Gaussian policy, clipping outside the distribution, no gSDE);
* ``sb3``: SB3 PPO with the same settings, no gSDE (``VecNormalize`` for the normalisation):
  the fair peer, the same algorithm in a maintained implementation;
* ``sb3_gsde``: SB3 PPO exactly as the zoo runs it (gSDE, sample frequency 4), the source of
  the published -172 +- 104 after 1e5 steps.

Per run: the mean return of the last 10 % of the training episodes (the stochastic policy as
it acts at the end), the learning curve, wall and CPU time. It passes when ours is not worse
than ``sb3`` beyond noise (Welch's t-test, one-sided, p > 0.05) and its mean lies within the
published standard deviation of the published mean.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine, write  # noqa: E402

from fedrl.ppo import train_gym  # noqa: E402

REFERENCE = {"source": "rl-baselines3-zoo benchmark, PPO (gSDE), Pendulum-v1, 1e5 steps",
             "mean": -172.0, "std": 104.0}
ZOO = {"n_steps": 1024, "gamma": 0.9, "gae_lambda": 0.95, "learning_rate": 1e-3,
       "n_epochs": 10, "batch_size": 64, "clip_range": 0.2, "ent_coef": 0.0}


def ours(seed: int, steps: int) -> list[float]:
    return train_gym("Pendulum-v1", steps, seed)


def sb3(seed: int, steps: int, gsde: bool) -> list[float]:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    venv = make_vec_env("Pendulum-v1", n_envs=4, seed=seed)
    env = VecNormalize(venv, gamma=ZOO["gamma"])
    extra = {"use_sde": True, "sde_sample_freq": 4} if gsde else {}
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **ZOO, **extra)
    model.learn(total_timesteps=steps)
    # every finished episode's return in the order they ended (Monitor wrappers, raw rewards)
    eps = []
    for m in venv.envs:
        eps += list(zip(m.get_episode_times(), m.get_episode_rewards()))
    return [float(r) for _, r in sorted(eps)]


def summary(returns: list[float], wall: float, cpu: float) -> dict:
    tail = returns[-max(1, len(returns) // 10):]
    return {"episodes": len(returns), "final_mean_return": float(np.mean(tail)),
            "final_std_return": float(np.std(tail)),
            "curve": [float(np.mean(returns[i:i + 20])) for i in range(0, len(returns), 20)],
            "wall_s": wall, "cpu_s": cpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100_000)
    args = ap.parse_args()
    from scipy import stats

    learners = {"ours": lambda s: ours(s, args.steps),
                "sb3": lambda s: sb3(s, args.steps, gsde=False),
                "sb3_gsde": lambda s: sb3(s, args.steps, gsde=True)}
    runs: dict[str, list[dict]] = {k: [] for k in learners}
    for seed in range(args.seeds):
        for name, fn in learners.items():          # interleaved: the same machine state
            t0, c0 = time.perf_counter(), time.process_time()
            rets = fn(seed)
            runs[name].append({"seed": seed} | summary(rets, time.perf_counter() - t0,
                                                        time.process_time() - c0))
            print(f"seed {seed} {name}: last-10% mean return "
                  f"{runs[name][-1]['final_mean_return']:.1f}", flush=True)
    finals = {k: np.array([r["final_mean_return"] for r in v]) for k, v in runs.items()}
    per = {k: {"mean": float(f.mean()), "std": float(f.std(ddof=1)) if f.size > 1 else 0.0,
               "median": float(np.median(f)),
               "wall_s_median": float(np.median([r["wall_s"] for r in runs[k]])),
               "cpu_s_median": float(np.median([r["cpu_s"] for r in runs[k]]))}
           for k, f in finals.items()}
    # H1: ours is worse than SB3 (one-sided Welch); pass when there is no evidence of it
    t = stats.ttest_ind(finals["ours"], finals["sb3"], equal_var=False, alternative="less")
    checks = {"not_worse_than_sb3": {"p_value": float(t.pvalue), "pass": bool(t.pvalue > 0.05)},
              "within_published_std": bool(abs(per["ours"]["mean"] - REFERENCE["mean"])
                                           <= REFERENCE["std"])}
    out = {"benchmark": "ppo_reference", "machine": machine(), "env": "Pendulum-v1",
           "steps": args.steps, "settings": ZOO, "reference": REFERENCE, "learners": per,
           "checks": checks, "runs": runs}
    write(args.json, out)


if __name__ == "__main__":
    main()
