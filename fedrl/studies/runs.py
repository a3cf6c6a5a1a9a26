"""Finished training runs, found by their configuration: what every study stands on.

A study asks the :class:`RunStore` for a :class:`~fedrl.train.config.TrainConfig`; the store
returns the run from ``ROOT/runs/<preset>-<mode>-<rule>-s<seed>-<key>/`` when it is finished,
resumes it from its last checkpoint when it is not, and trains it otherwise. ``<key>`` is
:meth:`TrainConfig.key` (a hash of everything that changes the result, not of ``envs``), so a
run is trained once and shared by every study that needs it. Evaluations are cached beside the
run, keyed by their own settings. Detector calibrations are cached per (preset, seed,
environment options): calibrating is the slow part of a first reset, and runs that differ only
in the learner share it.

Several processes may share one store (two studies at once on one ``ROOT``): whatever a store
trains, evaluates or caches is made under an exclusive lock (``ROOT/locks/``; POSIX ``flock``,
released by the system if the process dies), so a second process asking for a run another is
training waits for it and then reuses it, instead of training the same folder at the same time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from fedrl.train.config import TrainConfig
from fedrl.train.runfolder import RunFolder, RunFolderError, atomic_write_text

# bumped when evaluation results gain or change a field: older cached evaluations are redone
EVAL_VERSION = 3          # 3: islanding figures of no events are NaN, not 0
Progress = Callable[[str, int], None]       # (what, units done since the last call)
Notify = Callable[[str], None]              # a one-line message for the user


@contextlib.contextmanager
def exclusive(lock: Path, on_wait: Callable[[], None] | None = None) -> Iterator[None]:
    """Hold an exclusive lock on the file ``lock`` (created if missing) for the block.

    Another holder of the same lock, in another process or through another open file in this
    one, makes this wait; ``on_wait`` is called once before waiting. ``flock`` locks end with
    the process that holds them, so a killed process never leaves a stale lock. Without
    ``fcntl`` (Windows) the block runs unlocked.
    """
    try:
        import fcntl
    except ImportError:                  # pragma: no cover - not on POSIX
        yield
        return
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _jsonable(obj):
    """JSON for what a spec or a result may hold besides plain values: settings dataclasses
    (a sensitivity level's ``DetectorConfig``) as their fields, numpy scalars as numbers."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    return float(obj)


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=_jsonable).encode()
                          ).hexdigest()[:12]


@dataclass
class StoredRun:
    """A finished run: its folder, configuration, per-round metrics and deployed models."""

    folder: RunFolder
    config: TrainConfig
    metrics: list[dict]

    @property
    def final(self) -> dict:
        return self.folder.load_final()

    def extra(self, name: str) -> list[dict]:
        """Rows a study recorded beside the metrics while the run trained (``name.jsonl``)."""
        path = self.folder.root / f"{name}.jsonl"
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class RunStore:
    """Runs and evaluations under ``root``, reused by configuration (see the module doc)."""

    def __init__(self, root: str | Path, *, envs: int = 1,
                 progress: Progress | None = None, notify: Notify | None = None) -> None:
        self.root = Path(root)
        self.envs = envs
        self.progress = progress
        self.notify = notify

    def locked(self, path: Path) -> contextlib.AbstractContextManager[None]:
        """The store's exclusive lock for making ``path`` (a run folder or a cached file
        under the root): :func:`exclusive` on ``ROOT/locks/<path relative to the root>``."""
        rel = Path(path).resolve().relative_to(self.root.resolve())
        lock = self.root / "locks" / ("__".join(rel.parts) + ".lock")

        def waiting() -> None:
            if self.notify is not None:
                self.notify(f"waiting for another process making {rel}")
        return exclusive(lock, waiting)

    def cached_json(self, path: Path, make: Callable[[], dict]) -> dict:
        """The JSON object cached at ``path``, or ``make()``'s, written there atomically under
        the store's lock (a process that finds the lock taken waits and reads what the other
        one wrote)."""
        if path.exists():
            return json.loads(path.read_text())
        with self.locked(path):
            if path.exists():                    # another process made it meanwhile
                return json.loads(path.read_text())
            obj = make()
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(obj, default=_jsonable))
        return obj

    # ------------------------------------------------------------------ paths
    def folder(self, cfg: TrainConfig) -> RunFolder:
        name = f"{cfg.preset}-{cfg.mode}-{cfg.aggregator}-s{cfg.seed}-{cfg.key()}"
        return RunFolder(self.root / "runs" / name)

    def is_finished(self, cfg: TrainConfig) -> bool:
        return (self.folder(cfg).final / "model.pt").exists()

    def _calibration(self, cfg: TrainConfig) -> dict:
        path = self.root / "calibrations" / \
            f"{cfg.preset}-s{cfg.seed}-{_hash(cfg.env)}.json"

        def calibrate() -> dict:
            from fedrl.env import make_env
            env = make_env(cfg.preset, seed=cfg.seed, **cfg.env)
            env.reset(seed=cfg.seed)
            return env.calibration_state()
        return self.cached_json(path, calibrate)

    # ------------------------------------------------------------------ runs
    def run(self, cfg: TrainConfig, *, recorders: dict | None = None) -> StoredRun:
        """The finished run of ``cfg``: reused, resumed or trained now.

        ``recorders``: ``{name: fn(trainer) -> hook}`` installed on a run that trains here;
        each ``hook(round, ...)`` row it returns is appended to ``name.jsonl`` (see
        :func:`fedrl.studies.paper.aggregation_probe`). A finished run is never retrained for
        a recorder it lacks: ask for it before the run exists, or delete the run. A run
        another process is training is waited for and reused (module docstring)."""
        cfg = TrainConfig.from_dict({**cfg.to_dict(), "envs": self.envs})
        run = self.folder(cfg)
        if self.is_finished(cfg):
            return StoredRun(run, cfg, run.read_metrics())
        with self.locked(run.root):
            if self.is_finished(cfg):            # another process trained it meanwhile
                if self.progress is not None:
                    self.progress("round", cfg.rounds)
                return StoredRun(run, cfg, run.read_metrics())
            return self._train(cfg, run, recorders)

    def _train(self, cfg: TrainConfig, run: RunFolder, recorders: dict | None) -> StoredRun:
        """Resume or start ``cfg``'s run in ``run`` and train it to the end (lock held)."""
        from fedrl.train.loop import Trainer

        start, state = 0, None
        if run.config_path.exists():
            stored = TrainConfig.from_dict(run.read_config()["train"])
            if stored.key() != cfg.key():
                raise RunFolderError(f"{run.root} holds a run of another configuration")
            latest = run.latest_checkpoint()
            if latest is not None:
                start, state = latest
        else:
            run.check_fresh()
            run.write_config(cfg.to_dict(), {"study": True})
        calibration = self._calibration(cfg)
        atomic_write_text(run.root / "calibration.json", json.dumps(calibration))
        trainer = Trainer(cfg, run, calibration=calibration)
        if state is not None:
            trainer.load_state_dict(state)
        run.truncate_metrics(start)
        hooks = {}
        for name, make in (recorders or {}).items():
            path = run.root / f"{name}.jsonl"
            kept = [line for line in (path.read_text().splitlines() if path.exists() else [])
                    if line.strip() and json.loads(line)["round"] < start]
            atomic_write_text(path, "".join(k + "\n" for k in kept))
            hooks[name] = make(trainer)

        def on_round(row: dict) -> None:
            for name, hook in hooks.items():
                rec = hook.pop_row()
                if rec is not None:
                    with open(run.root / f"{name}.jsonl", "a") as fh:
                        fh.write(json.dumps(rec) + "\n")
            if self.progress is not None:
                self.progress("round", 1)
        trainer.on_round = on_round
        if self.progress is not None and start:
            self.progress("round", start)
        try:
            trainer.train()
        finally:
            trainer.close()
        rows = run.read_metrics()
        from fedrl.plots import plot_training_curves
        plot_training_curves(rows, run.root / "curves.png",
                             f"{cfg.preset}, {cfg.mode}, {cfg.aggregator}, seed {cfg.seed}")
        return StoredRun(run, cfg, rows)

    # ------------------------------------------------------------------ evaluations
    def evaluation(self, run: StoredRun, *, episodes: int, seed: int | None = None,
                   baselines: tuple[str, ...] = (), trained: tuple[str, ...] = ("trained",),
                   env_overrides: dict | None = None, recalibrate: bool = False) -> dict:
        """:func:`fedrl.train.evaluate.evaluate` of ``run``, cached beside it."""
        from fedrl.train.evaluate import EVAL_SEED, evaluate

        seed = EVAL_SEED if seed is None else seed
        spec = {"version": EVAL_VERSION, "episodes": episodes, "seed": seed,
                "baselines": list(baselines),
                "trained": list(trained), "env": env_overrides or {},
                "recalibrate": recalibrate}
        path = run.folder.root / "evaluations" / f"{_hash(spec)}.json"

        def run_evaluation() -> dict:
            result = evaluate(run.final, episodes=episodes, seed=seed, baselines=baselines,
                              trained=trained, env_overrides=env_overrides,
                              recalibrate=recalibrate,
                              progress=(lambda _: self.progress("policy", 1))
                              if self.progress is not None else None)
            return {"spec": spec, "result": result}
        return self.cached_json(path, run_evaluation)["result"]
