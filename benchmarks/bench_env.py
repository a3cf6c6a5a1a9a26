"""Environment speed: cluster steps per second on one core for both presets, their blocks
interleaved in one process (ieee30, ieee118, ieee30, ...), wall and CPU time, the time split by
stage.

    python benchmarks/bench_env.py --json benchmarks/results/bench_env.json

Per preset, after a first episode that fills the caches (``calibration_s`` is the detector's
warm-up inside ``reset``), ``--repeat`` timed blocks of ``--steps`` steps with random actions:
``steps_per_s`` is the mean over every timed step (all steps / all their wall time),
``steps_per_s_cpu`` the same on this process's CPU time, ``block_steps_per_s`` the median and
quartiles over the blocks (never the best block), and ``ms_per_step`` the mean CPU time per step of
each stage (``opf``, ``ac_check``, ``estimation``, ``detector``, ``other``) over all blocks.
``solver_call_ms_per_step`` is the part of ``opf`` spent in the compiled problem's solve call
(the data update, the solver library's solve and the unpacking of its answer; CPU time, as the
stages): the floor no change outside the solver's numerics can remove. Against the targets of
the step rate (``TARGETS``, CPU steps/s), ``other_budget_ms`` is what the rest of a step may
then cost to meet them, beside ``other_ms`` (CPU time per step less the solver call).

No peer: no other library provides this environment, and an earlier "pandapower env" figure
here was never run (a bound computed from one ``runpp``); the per-stage peers are in
``bench_opf.py`` (OPF, AC check), ``bench_powerflow.py`` and ``bench_estimation.py``.
"""

from __future__ import annotations

import argparse
import os
import time

import _pin  # noqa: F401  (thread variables before numpy)
import numpy as np
from _common import quiet, write
from harness import Contender, interleave, machine

from fedrl.env import STAGES, make_env
from gridopt.opf.compiled import CompiledProblem

# the step rates asked of the environment (cluster steps per CPU-second, random actions)
TARGETS = {"ieee30": 200.0, "ieee118": 110.0}


class SolverClock:
    """CPU time spent inside compiled-problem solve calls, summed while ``active``: the same
    clock as the stages and the rates, so ``other_ms`` subtracts like from like."""

    def __init__(self) -> None:
        self.total = 0.0
        self.active = False

    def install(self) -> None:
        """Wrap ``CompiledProblem.solve`` (the env's OPF calls it every step) once."""
        inner = CompiledProblem.solve

        def solve(problem: CompiledProblem):
            if not self.active:
                return inner(problem)
            t0 = time.process_time()
            try:
                return inner(problem)
            finally:
                self.total += time.process_time() - t0
        CompiledProblem.solve = solve


SOLVER_CLOCK = SolverClock()


class Runner:
    def __init__(self, preset: str, steps: int, seed: int, policy: str = "random") -> None:
        from fedrl.env.policies import make_policy
        self.env = make_env(preset, seed=seed)
        self.policy = None if policy == "random" else make_policy(policy, seed=seed)
        self.obs: dict = {}
        self.infos: dict = {}
        t0 = time.perf_counter()
        self.env.reset(seed=seed)
        self.calibration_s = time.perf_counter() - t0
        self.rng = np.random.default_rng(seed)
        self.steps = steps
        self.blocks: list[dict] = []
        self.run_steps(self.env.config.k_steps)        # fills the reference-cost cache

    def run_steps(self, n: int) -> None:
        env = self.env
        for _ in range(n):
            if not env.agents:
                self.obs, self.infos = env.reset()[0], {}
            acts = ({a: self.rng.uniform(env.action_space(a).low, env.action_space(a).high)
                     for a in env.agents} if self.policy is None
                    else self.policy(env, self.obs, self.infos))
            self.obs, _, _, _, self.infos = env.step(acts)

    def block(self, _x) -> None:
        self.env.timings = dict.fromkeys(STAGES, 0.0)
        SOLVER_CLOCK.total, SOLVER_CLOCK.active = 0.0, True
        try:
            self.run_steps(self.steps)
        finally:
            SOLVER_CLOCK.active = False
        self.blocks.append({**self.env.timings, "solver_call": SOLVER_CLOCK.total})


def summarise(r: Runner, c: dict, warmup: int) -> dict:
    wall = np.asarray(c["wall_s"])
    cpu = np.asarray(c["cpu_s"])
    timed = r.blocks[warmup:]
    n = r.steps * len(timed)
    rates = r.steps / wall
    q25, med, q75 = np.percentile(rates, [25, 50, 75])
    solver_ms = 1e3 * sum(b["solver_call"] for b in timed) / n
    cpu_ms = 1e3 * cpu.sum() / n
    out = {"steps_per_block": r.steps, "blocks": len(timed), "steps_timed": n,
            "steps_per_s": float(n / wall.sum()), "steps_per_s_cpu": float(n / cpu.sum()),
            "block_steps_per_s": {"median": float(med), "q25": float(q25), "q75": float(q75)},
            "block_steps_per_s_cpu_median": float(np.median(r.steps / cpu)),
            "ms_per_step": {k: 1e3 * sum(b[k] for b in timed) / n for k in STAGES},
            "solver_call_ms_per_step": solver_ms, "other_ms": cpu_ms - solver_ms,
            "calibration_s": r.calibration_s, "n_microgrids": len(r.env.possible_agents)}
    target = TARGETS.get(r.env.config.preset)
    if target is not None and r.policy is None:
        out.update(target_steps_per_s_cpu=target,
                   meets_target=bool(out["steps_per_s_cpu"] >= target),
                   other_budget_ms=1e3 / target - solver_ms)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--steps", type=int, default=240, help="steps per timed block")
    ap.add_argument("--repeat", type=int, default=5, help="timed blocks per preset")
    ap.add_argument("--presets", default="ieee30,ieee118")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="random",
                    help="the actions: random, or a scripted policy (max_mtd, eta_rule, ...)")
    ap.add_argument("--no-pin-core", action="store_true",
                    help="do not pin the process to one CPU core")
    args = ap.parse_args()
    quiet()
    if hasattr(os, "sched_setaffinity") and not args.no_pin_core:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import fedrl.env.core as core
    core._clock = time.process_time          # stage split in CPU time, as the rates' targets
    SOLVER_CLOCK.install()
    runners = {p: Runner(p, args.steps, args.seed, args.policy) for p in args.presets.split(",")}
    names = list(runners)
    warmup = 1
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}

    def timed(name):
        def run(x):
            c0, w0 = time.process_time(), time.perf_counter()
            runners[name].block(x)
            if x >= 0:
                wall[name].append(time.perf_counter() - w0)
                cpu[name].append(time.process_time() - c0)
        return Contender(name, run)

    # the harness interleaves the presets' blocks; each block's own clocks are kept above
    res = interleave([timed(n) for n in names], lambda r: r, reps=args.repeat, warmup=warmup,
                     ours=names[0])
    results = {"benchmark": "environment", "machine": machine(),
               "pinned_core": not args.no_pin_core, "policy": args.policy,
               "stage_clock": "process_time", "order": res["order"], "presets": {}}
    for n in names:
        results["presets"][n] = summarise(runners[n], {"wall_s": wall[n], "cpu_s": cpu[n]},
                                          warmup)
    write(args.json, results)


if __name__ == "__main__":
    main()
