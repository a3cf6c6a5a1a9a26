"""The ``brfed`` command line: one module per job (``grid``: pf, opf; ``audit``; ``simulate``;
``train``: train, evaluate; ``federation``: privacy; ``study``: the paper's studies), sharing
:mod:`fedrl.cli.common`.

Every sub-command prints a readable report, or with ``--json`` one JSON object on stdout whose
keys are a stable contract (documented in the README). Exit codes: 0 success, 2 bad input
(message on stderr), 3 the computation failed (an infeasible OPF, for instance; with
``--json`` the object then has ``"status"`` and ``"error"``), 130 interrupted (Ctrl-C), 143
terminated (SIGTERM, handled as Ctrl-C is: a run keeps its last finished round, a study logs
how it ended), 141 stdout closed early.

Heavy modules are imported inside the sub-command that needs them, so ``brfed pf`` does not
pay for torch. This is the only package that parses arguments or prints.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator, Sequence

from fedrl.cli.common import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_TERMINATED, InputError, Parser

# a write to a closed pipe (``brfed pf case118 | head -1``): 128 + SIGPIPE, as a C tool's
EXIT_BROKEN_PIPE = 141


class _Version(argparse.Action):
    """``--version``: the installed distribution's version, looked up only when asked."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0,
                         help=help)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from importlib.metadata import PackageNotFoundError, version
        try:
            text = version("brfedmappo")
        except PackageNotFoundError:
            text = "unknown (not installed)"
        print(f"brfed {text}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The ``brfed`` parser; building it imports no numerical library (``--help`` is fast)."""
    from fedrl.cli import audit, federation, grid, simulate, study, train

    p = Parser(
        prog="brfed",
        description="BR-FedMAPPO toolkit: power flow, OPF with moving-target defence, "
                    "FDI detection audits and federated MAPPO training for cyber-secure "
                    "interconnected microgrids.",
        epilog="CASE is a bundled case (case30, case118) or a path to a MATPOWER .m file. "
               "Run 'brfed COMMAND --help' for each command's options.")
    p.add_argument("--version", action=_Version, help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in (grid, audit, simulate, train, federation, study):
        module.add_parsers(sub)
    return p


@contextlib.contextmanager
def _one_line_warnings(command: str) -> Iterator[None]:
    """Warnings as one line each, ``brfed CMD: warning: ...``, without Python's source line
    and file path (they are about the input, not about our code); restored afterwards."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = str(message).strip()
        text = text.splitlines()[0] if text else category.__name__
        print(f"{command}: warning: {text}", file=sys.stderr if file is None else file)
    saved = warnings.showwarning
    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = saved


@contextlib.contextmanager
def _sigterm_as_ctrl_c(seen: dict) -> Iterator[None]:
    """SIGTERM (``kill PID``, a batch scheduler's stop, a container's shutdown) handled as
    Ctrl-C inside the block, so that a training run keeps its last finished round and a study
    logs how it ended instead of dying mid-write; ``seen["term"]`` tells the caller it came.
    Main thread only; the previous handler is restored afterwards."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame) -> None:
        seen["term"] = True
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        if previous is not None:             # None: a handler installed outside Python
            signal.signal(signal.SIGTERM, previous)


def _reported(exc: Exception) -> bool:
    """Is ``exc`` one of the typed errors whose message is for the user (bad input, a case or
    network that cannot be used)? The libraries' error modules are looked up only if loaded:
    an error of theirs implies they are, and ``--help`` or ``pf`` must not import them."""
    kinds: list[type] = [InputError, ValueError]
    for module, name in (("gridopt.errors", "GridoptError"),
                         ("detection.errors", "DetectionError")):
        loaded = sys.modules.get(module)
        if loaded is not None:
            kinds.append(getattr(loaded, name))
    return isinstance(exc, tuple(kinds))


def _quiet_broken_pipe() -> int:
    """The reader went away: say nothing more. stdout is pointed at /dev/null so that the
    interpreter's final flush does not raise (and print) again."""
    import os
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return EXIT_BROKEN_PIPE


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run the command; returns the exit code (see the module docstring)."""
    command = "brfed"
    seen = {"term": False}
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        command = f"brfed {args.command}"
        try:
            with _one_line_warnings(command), _sigterm_as_ctrl_c(seen):
                code = args.func(args)
            # a command that handled the interrupt itself says 130; SIGTERM's code is 143
            return EXIT_TERMINATED if seen["term"] and code == EXIT_INTERRUPTED else code
        except Exception as exc:
            if not _reported(exc):
                raise
            print(f"{command}: error: {exc}", file=sys.stderr)
            return EXIT_INPUT
    except KeyboardInterrupt:
        print(f"{command}: {'terminated' if seen['term'] else 'interrupted'}", file=sys.stderr)
        return EXIT_TERMINATED if seen["term"] else EXIT_INTERRUPTED
    except BrokenPipeError:
        return _quiet_broken_pipe()


if __name__ == "__main__":
    sys.exit(main())
