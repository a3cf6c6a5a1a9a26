"""brfed privacy and brfed study byzantine: the federation library's commands."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fedrl.cli.common import (
    EXIT_OK,
    InputError,
    check_writable,
    emit,
    finite_float,
    json_safe,
    require_positive,
    seed,
)


# ---------------------------------------------------------------------------- privacy
def cmd_privacy(args: argparse.Namespace) -> int:
    require_positive(args.sigma, "--sigma")
    require_positive(args.clip, "--clip")
    if args.rounds < 1:
        raise InputError("--rounds must be >= 1")
    if not 0 < args.delta < 1:
        raise InputError("--delta must be in (0, 1)")
    from fedrl.federation.privacy import PrivacyAccountant

    acc = PrivacyAccountant()
    try:
        acc.step(args.sigma, args.clip, args.rounds)
        eps = acc.epsilon(args.delta)
    except (ValueError, ZeroDivisionError, OverflowError):
        raise InputError(f"--sigma {args.sigma:g} / --clip {args.clip:g}: the noise multiplier "
                         f"{args.sigma / args.clip:g} is outside the range the RDP accountant "
                         "can evaluate") from None
    edge, upper = acc.edge_order, acc.upper_edge_order
    out = {"epsilon": eps, "delta": args.delta, "sigma": args.sigma, "clip": args.clip,
           "noise_multiplier": args.sigma / args.clip, "rounds": args.rounds,
           "sample_rate": 1.0, "accountant": "opacus.accountants.RDPAccountant",
           "optimal_order": acc.optimal_order, "optimal_order_at_edge": edge,
           "optimal_order_at_upper_edge": upper}
    if args.json:
        emit(out)
    else:
        print(f"{args.rounds} rounds of the Gaussian mechanism, noise multiplier "
              f"{out['noise_multiplier']:.4g} (sigma {args.sigma:g} / C {args.clip:g}), full "
              f"participation: ({eps:.4g}, {args.delta:g})-DP (Opacus RDP accountant)")
        if edge:
            print("note: the optimal Renyi order is the smallest tried; the noise is too "
                  "small for a meaningful guarantee")
        if upper:
            print(f"note: the optimal Renyi order is the largest tried ({acc.optimal_order:g});"
                  " the noise is so large that the true epsilon is smaller than this bound")
    return EXIT_OK


# ---------------------------------------------------------------------------- study
def cmd_study(args: argparse.Namespace) -> int:
    from fedrl.studies import byzantine_study, plot_byzantine

    if getattr(args, "dry_run", False):
        raise InputError("--dry-run: the synthetic Byzantine study trains nothing (it takes "
                         "seconds); --dry-run applies with --training")
    for option, value, low in (("--dim", args.dim, 1), ("--clients", args.clients, 2),
                               ("--seeds", args.seeds, 1)):
        if value < low:
            raise InputError(f"{option} must be >= {low}, got {value}")
    if not 1 <= args.byzantine < args.clients:
        raise InputError(f"--byzantine must be in [1, --clients - 1] = [1, {args.clients - 1}],"
                         f" got {args.byzantine}")
    if args.spread < 0:
        raise InputError(f"--spread must be >= 0 (a norm ratio), got {args.spread:g}")
    plot = args.plot or (str(Path(args.json).with_suffix(".png")) if args.json else None)
    if args.json:
        check_writable(args.json, "--json")
    if plot:
        check_writable(plot, "--plot" if args.plot else "--json (its .png beside it)")
        if args.json and Path(plot).resolve() == Path(args.json).resolve():
            raise InputError(f"--json {args.json} and the figure would be the same file; "
                             "give --plot PNG or a --json path that does not end in .png")
    try:
        out = byzantine_study(dim=args.dim, clients=args.clients, byzantine=args.byzantine,
                              seeds=args.seeds, spread=args.spread, seed=args.seed)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if plot:
        out["plot"] = str(plot_byzantine(out, plot))
    if args.json:
        Path(args.json).write_text(json.dumps(json_safe(out), indent=2) + "\n")
    rules = list(out["rules"])
    print(f"Byzantine robustness: {args.clients} clients, {args.byzantine} Byzantine, d = "
          f"{args.dim}, {args.seeds} seeds; aggregation error ||agg - mean(honest)||")
    print(f"{'attack':>12} {'dev.':>6} " + " ".join(f"{r:>15}" for r in rules))
    for a, errs in out["errors"].items():
        print(f"{a:>12} {out['deviation_ratio'][a]:>6.2f} "
              + " ".join(f"{errs[r]:>15.4g}" for r in rules))
    print(f"{'':>12} {'':>6} " + " ".join(f"{'(vs FedAvg)':>15}" for _ in rules))
    for a, red in out["reduction_vs_fedavg"].items():
        print(f"{a:>12} {'':>6} " + " ".join(f"{(red[r] or 0) * 100:>14.2f}%" for r in rules))
    if plot:
        print(f"wrote {out['plot']}")
    if args.json:
        print(f"wrote {args.json}")
    return EXIT_OK


def add_parsers(sub) -> None:
    pr = sub.add_parser(
        "privacy", help="cumulative (epsilon, delta) of DP-noised federation rounds",
        description="The privacy spent by R federation rounds in which every client clips its "
                    "encoder update to L2 norm C and adds N(0, sigma^2 I) (eq:dp_clip), all "
                    "clients taking part every round: Opacus' Renyi-DP accountant with noise "
                    "multiplier sigma / C and sample rate 1.")
    pr.add_argument("--sigma", type=finite_float, required=True,
                    help="absolute noise standard deviation of eq:dp_clip")
    pr.add_argument("--clip", type=finite_float, required=True, help="clipping norm C")
    pr.add_argument("--rounds", type=int, required=True, help="federation rounds R")
    pr.add_argument("--delta", type=finite_float, default=1e-5, help="target delta (1e-5)")
    pr.add_argument("--json", action="store_true", help="print one JSON object")
    pr.set_defaults(func=cmd_privacy)


def add_synthetic_byzantine_options(bz: argparse.ArgumentParser) -> None:
    """The synthetic Byzantine study's options (``brfed study byzantine`` without
    ``--training``)."""
    bz.add_argument("--dim", type=int, default=1000, help="update dimension (1000)")
    bz.add_argument("--clients", type=int, default=4, help="clients M (4)")
    bz.add_argument("--byzantine", type=int, default=1, help="Byzantine clients (1)")
    bz.add_argument("--spread", type=finite_float, default=0.3,
                    help="honest noise norm relative to the mean update norm (0.3)")
    bz.add_argument("--seed", type=seed, default=0)
    bz.add_argument("--json", metavar="PATH", help="write the results to this JSON file")
    bz.add_argument("--plot", metavar="PNG",
                    help="bar chart (default: beside --json, with a .png suffix)")
