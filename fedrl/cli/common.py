"""What every command shares: exit codes, the input error, parsing and output helpers."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

EXIT_OK, EXIT_INPUT, EXIT_FAILED, EXIT_INTERRUPTED = 0, 2, 3, 130


class InputError(Exception):
    """Bad command-line input: printed as ``brfed: error: ...`` with exit code 2."""


# ---------------------------------------------------------------------------- parsing helpers
def pairs(text: str | None, what: str, key_type: type = int) -> dict:
    """Parse ``K=V,K=V`` into a dict (``K`` as ``key_type``, ``V`` float)."""
    out: dict = {}
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise InputError(f"{what}: '{item}' is not of the form KEY=VALUE")
        k, v = item.split("=", 1)
        try:
            key, val = key_type(k.strip()), float(v.strip())
        except ValueError:
            raise InputError(f"{what}: '{item}' needs a {key_type.__name__} key and a "
                             "number") from None
        if key in out:
            raise InputError(f"{what}: {key} given twice")
        out[key] = val
    return out


def load(case: str):
    from gridopt import load_case
    return load_case(case)


def json_safe(obj: object) -> object:
    """JSON has no NaN or Infinity: they become null (e.g. an unconverged power flow)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def emit(obj: dict) -> None:
    json.dump(json_safe(obj), sys.stdout, indent=None, allow_nan=False)
    sys.stdout.write("\n")


def check_writable(path: str, option: str) -> None:
    """Fail before a long run, not after it, when an output file cannot be written."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{option} {path}: the folder {parent} does not exist")
    if p.is_dir():
        raise InputError(f"{option} {path} is a folder, not a file")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise InputError(f"{option} {path}: not writable")


def calibrate_with_progress(env, quiet: bool) -> None:
    """The first reset's detector calibration, with a progress bar on stderr."""
    from tqdm import tqdm

    if env.calibrated:
        return
    steps = env.config.warmup_steps or env.cluster.warmup_steps
    with tqdm(total=steps + len(env.mgs), desc="calibrating the detectors", unit="step",
              file=sys.stderr, disable=quiet, leave=False) as bar:
        def tick(done: int, total: int, what: str) -> None:
            bar.set_postfix_str(what, refresh=False)
            bar.update(done - bar.n)
        env.calibrate(progress=tick)

