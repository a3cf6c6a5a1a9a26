"""The ``brfed`` command line: one module per job (``grid``: pf, opf; ``audit``; ``simulate``;
``train``: train, evaluate; ``federation``: privacy; ``study``: the paper's studies), sharing
:mod:`fedrl.cli.common`.

Every sub-command prints a readable report, or with ``--json`` one JSON object on stdout whose
keys are a stable contract (documented in the README). Exit codes: 0 success, 2 bad input
(message on stderr), 3 the computation failed (an infeasible OPF, for instance; with
``--json`` the object then has ``"status"`` and ``"error"``), 130 interrupted.

Heavy modules are imported inside the sub-command that needs them, so ``brfed pf`` does not
pay for torch. This is the only package that parses arguments or prints.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from fedrl.cli.common import EXIT_INPUT, EXIT_INTERRUPTED, InputError


def build_parser() -> argparse.ArgumentParser:
    from fedrl.cli import audit, federation, grid, simulate, study, train

    p = argparse.ArgumentParser(
        prog="brfed",
        description="BR-FedMAPPO toolkit: power flow, OPF with moving-target defence, "
                    "FDI detection audits and federated MAPPO training for cyber-secure "
                    "interconnected microgrids.",
        epilog="CASE is a bundled case (case30, case118) or a path to a MATPOWER .m file. "
               "Run 'brfed COMMAND --help' for each command's options.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in (grid, audit, simulate, train, federation, study):
        module.add_parsers(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from gridopt.errors import GridoptError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (InputError, GridoptError, ValueError) as exc:
        print(f"brfed {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print(f"brfed {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
