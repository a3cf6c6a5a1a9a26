"""Environment speed: cluster steps per second on one core for both presets, the time split by
stage, beside what one pandapower.runpp AC check of the same case costs.

    python benchmarks/bench_env.py --json bench_env.json [--steps 480] [--repeat 3]

Rates and stages are in process CPU time by default (``--clock wall`` for wall time; the
machine is shared, and CPU time is what other processes disturb least). ``--policy`` picks
the actions (random, or a scripted policy such as ``max_mtd``; attacks as in the default
configuration).

Per preset: ``steps_per_s`` (random actions, after a first episode that fills the caches; the
best of ``--repeat`` blocks of ``--steps`` steps, as ``timeit`` advises, because on a shared
machine other processes only ever slow a block down; every block's rate is in
``steps_per_s_blocks``), ``ms_per_step`` by stage in that block (``opf``, ``ac_check``,
``estimation``, ``detector``, ``other``),
``calibration_s`` (the warm-up), ``pandapower_runpp_ms`` (one AC power flow of the base case) and
``pandapower_floor_steps_per_s`` (the rate an env built on pandapower could not exceed: one
runpp per microgrid per step and nothing else).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")        # one core, as the targets say
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine, median_ms, quiet, to_ppc, write  # noqa: E402

from fedrl.env import STAGES, make_env  # noqa: E402


def bench(preset: str, steps: int, seed: int, repeat: int = 3, clock: str = "cpu",
          policy: str = "random", peer: bool = True) -> dict:
    """One preset's rates and stage split, on ``clock`` (``cpu``: process time, what the
    issue's targets are in; ``wall``: perf_counter)."""
    import fedrl.env.core as core
    timer = time.process_time if clock == "cpu" else time.perf_counter
    core._clock = timer
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    env = make_env(preset, seed=seed)
    t0 = time.perf_counter()
    env.reset(seed=seed)
    calib = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    from fedrl.env.policies import make_policy
    scripted = None if policy == "random" else make_policy(policy, seed=seed)
    state = {"obs": {}, "infos": {}}

    def episode_steps(n):
        done = 0
        while done < n:
            if not env.agents:
                state["obs"], state["infos"] = env.reset()[0], {}
            acts = ({a: rng.uniform(env.action_space(a).low, env.action_space(a).high)
                     for a in env.agents} if scripted is None
                    else scripted(env, state["obs"], state["infos"]))
            state["obs"], _, _, _, state["infos"] = env.step(acts)
            done += 1

    episode_steps(env.config.k_steps)                  # fills the reference-cost cache
    blocks = []
    for _ in range(repeat):
        env.timings = dict.fromkeys(STAGES, 0.0)
        t0 = timer()
        episode_steps(steps)
        blocks.append((steps / (timer() - t0), dict(env.timings)))
    rate, timings = max(blocks, key=lambda b: b[0])
    out = {"steps": steps, "steps_per_s": rate,
           "steps_per_s_blocks": [b[0] for b in blocks], "calibration_s": calib,
           "ms_per_step": {k: 1e3 * v / steps for k, v in timings.items()},
           "n_microgrids": len(env.possible_agents), "clock": clock, "policy": policy}
    if not peer:
        return out
    import pandapower as pp
    from pandapower.converter.pypower import from_ppc
    case = env.mgs[0].net.case
    try:
        net = from_ppc(to_ppc(case), f_hz=60, validate_conversion=False)
        pp.runpp(net)
        out["pandapower_runpp_ms"] = median_ms(lambda: pp.runpp(net), repeat=20)
        out["pandapower_floor_steps_per_s"] = 1e3 / (out["pandapower_runpp_ms"]
                                                     * out["n_microgrids"])
    except Exception as exc:
        out["pandapower_error"] = f"{type(exc).__name__}: {exc}"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--steps", type=int, default=480, help="steps per timed block")
    ap.add_argument("--repeat", type=int, default=3, help="timed blocks (the best is reported)")
    ap.add_argument("--presets", default="ieee30,ieee118")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="time rates and stages by process CPU time (default) or wall time")
    ap.add_argument("--policy", default="random",
                    help="random, or a scripted policy of fedrl.env.policies (max_mtd, ...)")
    ap.add_argument("--no-peer", action="store_true", help="skip the pandapower runpp floor")
    args = ap.parse_args()
    quiet()
    results = {"benchmark": "environment", "machine": machine(), "presets": {}}
    for name in args.presets.split(","):
        results["presets"][name] = bench(name, args.steps, args.seed, args.repeat,
                                         args.clock, args.policy, peer=not args.no_peer)
    write(args.json, results)


if __name__ == "__main__":
    main()
