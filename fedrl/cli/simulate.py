"""brfed simulate: the cluster environment under attack with a scripted policy."""

from __future__ import annotations

import argparse
import sys

from fedrl.cli.common import (
    EXIT_OK,
    InputError,
    calibrate_with_progress,
    check_writable,
    emit,
    seed,
)

# fedrl.env.policies.POLICIES, spelt out so that --help does not import the environment (a
# test checks that the two agree)
POLICIES = ("zero", "max_mtd", "random", "eta_rule", "oracle_island", "oracle_island_mtd",
            "island_always")


# ---------------------------------------------------------------------------- simulate
def cmd_simulate(args: argparse.Namespace) -> int:
    from detection.detector import MIN_CALIBRATION_STEPS

    if args.steps < 1:
        raise InputError("--steps must be >= 1")
    overrides = {}
    if args.warmup is not None:
        # checked before the warm-up runs, not by the calibration after it
        if args.warmup < MIN_CALIBRATION_STEPS:
            raise InputError(f"--warmup must be >= {MIN_CALIBRATION_STEPS} steps (the "
                             f"detectors' shortest calibration buffer), got {args.warmup}")
        overrides["warmup_steps"] = args.warmup
    if args.plot:
        check_writable(args.plot, "--plot")
    from tqdm import tqdm

    from fedrl.env import make_env
    from fedrl.env.policies import make_policy, summarize

    quiet = args.json or args.quiet
    env = make_env(args.preset, seed=args.seed, **overrides)
    calibrate_with_progress(env, quiet=quiet)
    obs, _ = env.reset(seed=args.seed)
    policy = make_policy(args.policy, args.seed)
    agents = list(env.possible_agents)
    log: list[dict] = []
    infos: dict = {}
    episode = 0
    # the run's bar on stderr; table rows go through it (tqdm.write) so neither garbles the other
    bar = tqdm(total=args.steps, desc="simulating", unit="step", file=sys.stderr,
               disable=quiet, leave=False)

    def say(line: str) -> None:
        if bar.disable:
            print(line)
        else:
            bar.write(line, file=sys.stdout)
    if not args.json:
        head = " ".join(f"{a:>26}" for a in agents)
        say(f"{'step':>4} {head}")
        say(f"{'':>4} " + " ".join(f"{'atk flg iso  imb MW  reward':>26}" for _ in agents))
    with bar:
        for t in range(args.steps):
            if not env.agents:
                obs, _ = env.reset()
                infos = {}
                episode += 1
            acts = policy(env, obs, infos)
            obs, rew, _, _, infos = env.step(acts)
            log.append({"episode": episode, "step": t, "mg": infos, "reward": rew})
            if not args.json:
                cells = []
                for a in agents:
                    i = infos[a]
                    atk = {"sparse": "SPR", "stealthy": "STL", None: " . "}[i["attack"]["kind"]]
                    flag = " F " if i["detector"]["flag"] else " . "
                    iso = " I " if i["islanded"] else " . "
                    cells.append(f"{atk:>4}{flag}{iso}{i['imbalance_mw']:>8.2f}{rew[a]:>9.3f}")
                say(f"{t:>4} " + " ".join(f"{c:>26}" for c in cells))
            bar.update(1)
    summary = summarize(log, agents, env.cluster.dt_h)
    out = {"preset": args.preset, "policy": args.policy, "steps": args.steps, "seed": args.seed,
           "metrics": summary, "islanding": env.islanding_statistics(),
           "devices": env.describe()}
    if args.plot:
        from fedrl.plots import plot_simulation
        out["plot"] = str(plot_simulation(log, agents, env.cluster.v_band, args.plot,
                                          f"{args.preset}, {args.policy} policy, seed "
                                          f"{args.seed}"))
    if args.json:
        out["log"] = [{"step": r["step"], "reward": r["reward"],
                       "mg": {a: {k: v for k, v in r["mg"][a].items() if k != "soc_mwh"}
                              for a in agents}} for r in log]
        emit(out)
        return EXIT_OK
    print()
    print(f"{'':>6} {'recall':>7} {'stl.bur':>7} {'spr.bur':>7} {'prec.':>6} {'FPR':>6} "
          f"{'eta_q':>6} {'reward':>8} {'dC $/h':>8} {'|imb| MW':>9} {'shed MWh':>9}")
    for a in agents + ["mean"]:
        m = summary[a]
        print(f"{a:>6} {m['step_recall']:>7.3f} {m['stealthy_burst_recall']:>7.3f} "
              f"{m['sparse_burst_recall']:>7.3f} {m['precision']:>6.3f} {m['fpr']:>6.3f} "
              f"{m['eta_q']:>6.3f} {m['mean_reward']:>8.3f} {m['mean_delta_cost']:>8.2f} "
              f"{m['mean_abs_imbalance_mw']:>9.2f} {m['shed_mwh']:>9.3f}")
    st = out["islanding"]
    if st["events"]:
        print(f"islanding: {st['events']} events ({st['open_events']} still open), "
              f"{st['attack_triggered_fraction']:.0%} during an attack, median duration "
              f"{st['median_duration']:.0f} steps, shed {st['shed_energy_mwh']:.3f} MWh")
    else:
        print("islanding: no events")
    if args.plot:
        print(f"wrote {out['plot']}")
    return EXIT_OK


def add_parsers(sub) -> None:
    si = sub.add_parser(
        "simulate", help="run the microgrid cluster under attack with a scripted policy",
        description="Run the PettingZoo cluster environment with a scripted policy under FDI "
                    "attack bursts: a per-step table of attacks, detector flags, islanding, "
                    "the import imbalance and rewards, then detection metrics, costs and "
                    "islanding statistics per microgrid.",
        epilog="Policies: zero (no action, no MTD), max_mtd (every D-FACTS device at +-20 % "
               "with random signs every step), random (uniform over the action spaces), "
               "eta_rule (maximal MTD while the anomaly score exceeds 0.2, islanding while it "
               "exceeds 0.5), oracle_island / oracle_island_mtd (island exactly during "
               "attacks, reading the attack schedule: an upper bound), island_always.")
    si.add_argument("--preset", choices=("ieee30", "ieee118"), default="ieee30",
                    help="the microgrid cluster: four MGs cut from IEEE 30 or 118 (ieee30)")
    si.add_argument("--steps", type=int, default=96, help="steps to run (96 = two days)")
    si.add_argument("--policy", choices=POLICIES, default="zero",
                    help="the scripted defender (zero; see below)")
    si.add_argument("--seed", type=seed, default=0,
                    help="seed of the loads, the attack bursts and the policy (0)")
    si.add_argument("--warmup", type=int, default=None,
                    help="detector calibration steps (default: the preset's, 200 / 280)")
    si.add_argument("--plot", metavar="PNG",
                    help="draw voltages, costs, attacks, flags and islanding to this file")
    si.add_argument("--json", action="store_true", help="print one JSON object (with the log)")
    si.add_argument("--quiet", action="store_true",
                    help="no progress bars on stderr (--json implies it)")
    si.set_defaults(func=cmd_simulate)
