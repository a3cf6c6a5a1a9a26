"""A training run on disk: its configuration, metrics, checkpoints and final model.

::

    RUN/
      config.json         the resolved TrainConfig, package versions, the git commit
      calibration.json    the environment's frozen detector calibration (reused on resume)
      metrics.jsonl       one JSON object per finished round (at least "round", "mean_reward")
      metrics.csv         the same, flattened, for spreadsheets
      checkpoints/        round_NNNN.pt after every round: written to a temporary file and
                          renamed (atomic), the last ``keep`` kept
      final/              model.pt (every client's encoder, heads, normaliser) when done
      curves.png          reward, recall and FPR per round and MG

Nothing is overwritten by a run started on a folder that already holds another run: the
trainer refuses (see :meth:`RunFolder.check_fresh`), and ``--resume`` continues only a run of
the same configuration.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import subprocess
from pathlib import Path

CHECKPOINT_GLOB = "round_*.pt"


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (the message says why)."""


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        elif isinstance(v, (list, tuple)):
            out[key] = json.dumps(v)
        else:
            out[key] = v
    return out


def versions() -> dict:
    """The installed versions of the libraries a run's numbers depend on, read from the
    package metadata: nothing is imported for it (importing ``opacus`` would run its
    ``logging.basicConfig`` and print every library's log records twice, Flower's included)."""
    from importlib.metadata import PackageNotFoundError, version
    out: dict = {"python": platform.python_version()}
    for name in ("numpy", "scipy", "torch", "cvxpy", "clarabel", "pettingzoo", "gymnasium",
                 "opacus", "brfedmappo"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:                        # pragma: no cover
            out[name] = None
    return out


def git_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


class RunFolder:
    """Paths and files of one run."""

    def __init__(self, root: str | Path, keep: int = 3) -> None:
        self.root = Path(root)
        self.keep = keep

    @property
    def config_path(self) -> Path:
        return self.root / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def final(self) -> Path:
        return self.root / "final"

    # ------------------------------------------------------------------ checks
    def check_fresh(self) -> None:
        """Refuse a folder that already holds a run (or anything that is not a folder)."""
        if self.root.exists() and not self.root.is_dir():
            raise RunFolderError(f"{self.root} exists and is not a folder")
        if self.config_path.exists() or self.metrics_path.exists():
            raise RunFolderError(f"{self.root} already holds a run; resume it with --resume "
                                 f"{self.root} or choose another --out")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise RunFolderError(f"cannot write to {self.root}: {exc.strerror}") from None

    # ------------------------------------------------------------------ config
    def write_config(self, config: dict, extra: dict | None = None) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        payload = {"train": config, "versions": versions(), "git_commit": git_commit()}
        payload.update(extra or {})
        atomic_write_text(self.config_path, json.dumps(payload, indent=2) + "\n")

    def read_config(self) -> dict:
        if not self.config_path.exists():
            raise RunFolderError(f"{self.root} holds no run (no config.json)")
        try:
            return json.loads(self.config_path.read_text())
        except json.JSONDecodeError as exc:
            raise RunFolderError(f"{self.config_path} is corrupt: {exc}") from None

    # ------------------------------------------------------------------ metrics
    def append_metrics(self, row: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.metrics_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self.write_csv()

    def read_metrics(self) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        rows = []
        for line in self.metrics_path.read_text().splitlines():
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    break                     # a half-written last line: the round in flight
        return rows

    def truncate_metrics(self, rounds: int) -> list[dict]:
        """Keep the rows of the first ``rounds`` rounds (a resume drops what came after the
        last checkpoint)."""
        rows = [r for r in self.read_metrics() if r["round"] < rounds]
        atomic_write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
        self.write_csv(rows)
        return rows

    def write_csv(self, rows: list[dict] | None = None) -> None:
        rows = self.read_metrics() if rows is None else rows
        if not rows:
            return
        flat = [_flatten(r) for r in rows]
        keys: list[str] = []
        for f in flat:
            keys += [k for k in f if k not in keys]
        tmp = self.root / "metrics.csv.tmp"
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(flat)
        os.replace(tmp, self.root / "metrics.csv")

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, round_: int, state: dict) -> Path:
        import io

        import torch
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        torch.save(state, buf)
        path = self.checkpoints / f"round_{round_:04d}.pt"
        atomic_write_bytes(path, buf.getvalue())
        old = sorted(self.checkpoints.glob(CHECKPOINT_GLOB))[:-self.keep]
        for p in old:
            p.unlink(missing_ok=True)
        return path

    def latest_checkpoint(self) -> tuple[int, dict] | None:
        """``(rounds done, state)`` of the newest readable checkpoint, or None."""
        import torch
        for path in sorted(self.checkpoints.glob(CHECKPOINT_GLOB), reverse=True):
            try:
                state = torch.load(path, map_location="cpu", weights_only=False)
            except Exception as exc:
                raise RunFolderError(f"checkpoint {path} is corrupt ({type(exc).__name__}); "
                                     "delete it to resume from the one before") from None
            return int(state["rounds_done"]), state
        return None

    def save_final(self, state: dict) -> Path:
        import io

        import torch
        self.final.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        torch.save(state, buf)
        path = self.final / "model.pt"
        atomic_write_bytes(path, buf.getvalue())
        return path

    def load_final(self) -> dict:
        import torch
        path = self.final / "model.pt"
        if not path.exists():
            raise RunFolderError(f"{self.root} has no final model (final/model.pt): the run "
                                 "did not finish; resume it first")
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:
            raise RunFolderError(f"{path} is corrupt ({type(exc).__name__})") from None
