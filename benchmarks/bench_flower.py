"""What Flower costs per round: the in-process loop, Flower's simulation engine and a real
localhost deployment (a SuperLink and four SuperNodes as subprocesses) on the same small
configuration (ieee30, ties scheduled, the same calibration).

    python benchmarks/bench_flower.py --json benchmarks/results/bench_flower.json
           [--repeats 3] [--rounds 3] [--episodes 2] [--k-steps 48]

Each engine trains ``--rounds`` rounds from scratch, ``--repeats`` times, the engines
interleaved (in-process, simulation, deployment, in-process, ...) so that a machine shared
with other jobs loads them alike. Per run: the wall time of the whole run (start-up included)
and of each round as its metrics row records it (the server's ``wall_s``: from sending the
round's encoder to aggregating the uploads), and the CPU time of this process (for Flower the
MGs' work is in other processes: Ray's workers, the SuperNodes' ClientApps). Reported:
medians over the repeats, and the overhead per round of each Flower engine over the
in-process loop.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("FLWR_TELEMETRY_ENABLED", "0")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from _common import machine, write  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENGINES = ("inprocess", "simulation", "deployment")


def _config(rounds: int, episodes: int, k_steps: int):
    from fedrl.train.config import TrainConfig
    return TrainConfig(preset="ieee30", seed=0, rounds=rounds, episodes=episodes, envs=1,
                       ties="scheduled", env={"k_steps": k_steps})


def run_inprocess(cfg, calibration: dict, folder: Path) -> list[dict]:
    """The in-process loop (every MG in this process)."""
    from fedrl.train.loop import Trainer
    tr = Trainer(cfg, None, calibration=calibration)
    rows = [tr.run_round(r) for r in range(cfg.rounds)]
    tr.close()
    return rows


def run_simulation(cfg, calibration: dict, folder: Path) -> list[dict]:
    """Flower's simulation engine (Ray, one virtual SuperNode per MG)."""
    from fedrl.flower.simulation import train_flower
    rows, _ = train_flower(cfg, None, calibration=calibration, state_root=folder / "nodes")
    return rows


def run_deployment(cfg, calibration: dict, folder: Path) -> list[dict]:
    """A SuperLink and four SuperNodes on localhost, the bundle submitted with ``flwr run``."""
    from fedrl.flower.localhost import LocalDeployment
    cal = folder / "calibration.json"
    cal.write_text(json.dumps(calibration))
    train = folder / "train.json"
    train.write_text(json.dumps(cfg.to_dict()))
    out = folder / "run"
    with LocalDeployment(folder / "deploy", ROOT / "deploy" / "flower") as dep:
        dep.start_superlink()
        for mg in cfg.client_names():
            dep.start_supernode(mg, {"mg": mg, "state-dir": str(folder / "nodes" / mg),
                                     "calibration": str(cal)})
        dep.submit(f"out='{out}' train-config='{train}' client-records='{folder / 'nodes'}'")
        t0 = time.monotonic()
        while not dep.finished():
            if time.monotonic() - t0 > 1800 or dep.procs["superlink"].poll() is not None:
                raise RuntimeError(f"the deployment did not finish\n{dep.tail()}")
            time.sleep(0.1)
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    if len(rows) != cfg.rounds:
        raise RuntimeError(f"{len(rows)} of {cfg.rounds} rounds")
    return rows


RUNNERS = {"inprocess": run_inprocess, "simulation": run_simulation,
           "deployment": run_deployment}


def measure(engine: str, cfg, calibration: dict) -> dict:
    """One run of ``engine``: wall and CPU time of the run, the rows' round times."""
    with tempfile.TemporaryDirectory(prefix=f"bench-flower-{engine}-") as tmp:
        c0, t0 = time.process_time(), time.perf_counter()
        rows = RUNNERS[engine](cfg, calibration, Path(tmp))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rounds = [float(r["wall_s"]) for r in rows]
    return {"wall_s": wall, "process_cpu_s": cpu, "round_wall_s": rounds,
            "startup_s": wall - sum(rounds), "mean_reward": [r["mean_reward"] for r in rows]}


def summarise(runs: list[dict]) -> dict:
    """Medians over the repeats of one engine."""
    med = statistics.median
    per_round = [med(r["round_wall_s"]) for r in runs]
    later = [med(r["round_wall_s"][1:]) for r in runs if len(r["round_wall_s"]) > 1]
    return {"wall_s": med(r["wall_s"] for r in runs),
            "wall_per_round_s": med(r["wall_s"] / len(r["round_wall_s"]) for r in runs),
            "round_s": med(per_round),
            "round_after_first_s": med(later) if later else None,
            "first_round_s": med(r["round_wall_s"][0] for r in runs),
            "startup_s": med(r["startup_s"] for r in runs),
            "process_cpu_s": med(r["process_cpu_s"] for r in runs),
            "process_cpu_per_round_s": med(r["process_cpu_s"] / len(r["round_wall_s"])
                                           for r in runs)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default=None)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--k-steps", type=int, default=48)
    p.add_argument("--engines", nargs="+", choices=ENGINES, default=list(ENGINES))
    args = p.parse_args()

    import flwr
    import torch

    from fedrl.env import make_env
    cfg = _config(args.rounds, args.episodes, args.k_steps)
    env = make_env(cfg.preset, seed=cfg.seed, ties="scheduled", **cfg.env)
    env.reset(seed=cfg.seed)
    calibration = env.calibration_state()
    runs: dict[str, list[dict]] = {e: [] for e in args.engines}
    for i in range(args.repeats):                   # interleaved
        for engine in args.engines:
            res = measure(engine, cfg, calibration)
            runs[engine].append(res)
            print(f"[{i + 1}/{args.repeats}] {engine}: {res['wall_s']:.1f} s, rounds "
                  f"{[round(x, 2) for x in res['round_wall_s']]}", flush=True)
    summary = {e: summarise(r) for e, r in runs.items()}
    base = summary.get("inprocess")
    if base is not None:
        for e in args.engines:
            if e != "inprocess":
                s = summary[e]
                s["overhead_per_round_s"] = s["round_s"] - base["round_s"]
                s["overhead_wall_per_round_s"] = s["wall_per_round_s"] - base["wall_per_round_s"]
                s["ratio_wall"] = s["wall_s"] / base["wall_s"]
    info = machine()
    info.update({"flwr": flwr.__version__, "torch": torch.__version__,
                 "load_avg_at_end": list(os.getloadavg())})
    write(args.json, {"benchmark": "flower", "machine": info,
                      "config": {"preset": cfg.preset, "rounds": cfg.rounds,
                                 "episodes": cfg.episodes, "k_steps": args.k_steps,
                                 "ties": cfg.ties, "mgs": len(cfg.client_names())},
                      "repeats": args.repeats, "interleaved": True,
                      "summary": summary, "runs": runs})


if __name__ == "__main__":
    main()
