"""What every command shares: exit codes, the input error, parsing and output helpers."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

EXIT_OK, EXIT_INPUT, EXIT_FAILED, EXIT_INTERRUPTED = 0, 2, 3, 130
EXIT_TERMINATED = 143                        # 128 + SIGTERM, as a C tool killed by it


class InputError(Exception):
    """Bad command-line input: printed as ``brfed: error: ...`` with exit code 2."""


# ---------------------------------------------------------------------------- parsing helpers
class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line naming the option (exit code 2), with a
    pointer to the command's help instead of the usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def finite_float(text: str) -> float:
    """An option's number: NaN and infinities are refused (argparse names the option)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def voltage_band(text: str) -> tuple[float, float]:
    """``LO,HI`` in p.u. with ``0 < LO < HI``, both finite (argparse names the option)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise argparse.ArgumentTypeError(f"'{text}' is not of the form LO,HI (p.u.), e.g. "
                                         "0.95,1.05")
    lo, hi = (finite_float(p) for p in parts)
    if not 0.0 < lo < hi:
        raise argparse.ArgumentTypeError(f"'{text}': need 0 < LO < HI (p.u.)")
    return lo, hi


def seed(text: str) -> int:
    """A random seed: an integer >= 0 (what numpy's generators take)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"a seed must be an integer >= 0, got {value}")
    return value


def pairs(text: str | None, what: str, key_type: type = int) -> dict:
    """Parse ``K=V,K=V`` into a dict (``K`` as ``key_type``, ``V`` a finite float).

    An empty item (``10=0.1,,15=0.2``), a repeated key or a non-finite value is refused with
    the option's name rather than ignored."""
    out: dict = {}
    if text is None:
        return out
    if not text.strip():
        raise InputError(f"{what}: empty; give KEY=VALUE pairs separated by commas")
    for item in text.split(","):
        item = item.strip()
        if not item:
            raise InputError(f"{what} {text}: an empty item between commas")
        if "=" not in item:
            raise InputError(f"{what}: '{item}' is not of the form KEY=VALUE")
        k, v = item.split("=", 1)
        try:
            key, val = key_type(k.strip()), float(v.strip())
        except ValueError:
            raise InputError(f"{what}: '{item}' needs a {key_type.__name__} key and a "
                             "number") from None
        if not math.isfinite(val):
            raise InputError(f"{what}: '{item}': the value must be a finite number")
        if key in out:
            raise InputError(f"{what}: {key} given twice")
        out[key] = val
    return out


def items(text: str, what: str) -> list[str]:
    """Split ``A,B,C`` into its items, refusing an empty list or an empty item (``a,,b``)
    with the option's name rather than ignoring it."""
    if not text.strip():
        raise InputError(f"{what}: empty; give items separated by commas")
    out = [t.strip() for t in text.split(",")]
    if not all(out):
        raise InputError(f"{what} {text}: an empty item between commas")
    return out


def writable_folder(path: str, option: str, *, create: bool = True) -> None:
    """Fail before any work when ``path`` cannot hold output: the folder is made (with
    ``create``) and a file is created in it and removed again, which also tells a read-only
    folder when running as root (``os.access`` says yes to everything there). Without
    ``create`` a missing folder is only checked to lie under an existing one."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"{option} {path} is a file, not a folder")
    if not p.exists() and not create:
        return
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".brfed-write-check-"):
            pass
    except OSError as exc:
        raise InputError(f"{option} {path}: not writable ({exc.strerror})") from None


def require_buses(case, buses, option: str) -> None:
    """Every bus number in ``buses`` is one of ``case``'s (MATPOWER numbers), or an error
    naming ``option``."""
    known = set(int(b) for b in case.bus_numbers)
    missing = [int(b) for b in buses if int(b) not in known]
    if missing:
        raise InputError(f"{option}: bus {', '.join(map(str, missing))} is not in {case.name} "
                         f"(its buses are numbered {min(known)}..{max(known)}, "
                         f"{len(known)} of them)")


def require_branch_rows(case, rows, option: str) -> None:
    """Every 1-based branch row in ``rows`` exists in ``case``, or an error naming
    ``option``."""
    n = case.branch.shape[0]
    bad = [int(r) for r in rows if not 1 <= int(r) <= n]
    if bad:
        raise InputError(f"{option}: branch row {', '.join(map(str, bad))} does not exist "
                         f"({case.name} has rows 1..{n})")


def require_positive(value: float, option: str, unit: str = "") -> None:
    """Refuse a value that is not a finite number > 0, naming the option."""
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{option} must be a finite number > 0{unit}, got {value:g}")


def require_at_least(value: int, option: str, low: int) -> None:
    """Refuse an integer below ``low``, naming the option."""
    if value < low:
        raise InputError(f"{option} must be >= {low}, got {value}")


def load(case: str):
    """A bundled case by name or a MATPOWER file by path (an empty name refused here, not
    read as the current folder)."""
    from gridopt import load_case
    if not case.strip():
        raise InputError("CASE is empty: give a bundled case (case30, case118) or a MATPOWER "
                         ".m file")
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
    """Fail before a long run, not after it, when an output file cannot be written: the file
    is opened for appending (and removed again if it did not exist), which also tells a
    read-only folder when running as root, where ``os.access`` says yes to everything."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{option} {path}: the folder {parent} does not exist")
    if p.is_dir():
        raise InputError(f"{option} {path} is a folder, not a file")
    existed = p.exists()
    try:
        with open(p, "a"):
            pass
    except OSError as exc:
        raise InputError(f"{option} {path}: not writable ({exc.strerror})") from None
    if not existed:
        p.unlink(missing_ok=True)


@contextlib.contextmanager
def solver_output_to_stderr() -> Iterator[None]:
    """Send whatever is written to file descriptor 1 meanwhile (a solver library's banner,
    printed from C: HiGHS's) to stderr, so stdout carries only the command's own output."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:             # no file descriptor 1 (an embedded interpreter): nothing to do
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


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

