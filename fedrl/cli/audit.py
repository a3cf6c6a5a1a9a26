"""brfed audit: the residual audit of stealthy attacks under a D-FACTS perturbation."""

from __future__ import annotations

import argparse

from fedrl.cli.common import (
    EXIT_OK,
    InputError,
    emit,
    finite_float,
    items,
    load,
    pairs,
    require_branch_rows,
    require_buses,
    seed,
)

TAU_MAX = 10.0      # --tau: believed loads at most 11 times the real ones (1e300 overflowed)


# ---------------------------------------------------------------------------- audit
def cmd_audit(args: argparse.Namespace) -> int:
    from detection import run_audit

    case = load(args.case)
    dfacts = pairs(args.dfacts, "--dfacts")
    for row, dx in dfacts.items():
        if dx <= -1.0:
            raise InputError(f"--dfacts {row}={dx}: the reactance change must be > -1 (x > 0)")
    # an option of another attack would be ignored without a word: refuse it instead
    for option, value, attacks in (("--tau", args.tau, ("load",)), ("--tie", args.tie, ("load",)),
                                   ("--rho", args.rho, ("sparse",)),
                                   ("--scale", args.scale, ("stealthy",)),
                                   ("--targets", args.targets, ("stealthy",))):
        if value is not None and args.attack not in attacks:
            raise InputError(f"{option} applies to --attack {' or '.join(attacks)} only, not "
                             f"--attack {args.attack}")
    # only the options given reach run_audit: its own defaults stand for the others
    given = {k: getattr(args, k) for k in ("tau", "rho", "scale") if getattr(args, k) is not None}
    if not -1.0 < given.get("tau", 0.0) <= TAU_MAX:
        raise InputError(f"--tau must be in (-1, {TAU_MAX:g}] (loads stay positive; at most "
                         f"{TAU_MAX + 1:g} times their level), got {args.tau:g}")
    if not 0.0 < given.get("rho", 1.0) <= 1.0:
        raise InputError(f"--rho must be in (0, 1] (a fraction of the channels), got "
                         f"{args.rho:g}")
    if given.get("scale", 0.0) < 0:
        raise InputError(f"--scale must be >= 0 (a standard deviation), got {args.scale:g}")
    require_branch_rows(case, dfacts, "--dfacts")
    targets = None
    if args.targets is not None:
        try:
            targets = [int(t) for t in items(args.targets, "--targets")]
        except ValueError:
            raise InputError("--targets takes comma-separated bus numbers") from None
        require_buses(case, targets, "--targets")
    if not 0 < args.alpha < 1:
        raise InputError(f"--alpha must be in (0, 1), got {args.alpha}")
    if args.trials < 1:
        raise InputError("--trials must be >= 1")
    if args.sigma is not None and args.sigma <= 0:
        raise InputError("--sigma must be positive")
    if args.accuracy is not None and not args.accuracy > 0:
        raise InputError("--accuracy must be positive")
    if args.accuracy is not None and (args.sigma is not None or args.model != "dc"):
        raise InputError("--accuracy sets the DC meters' sigma: not with --sigma or --model ac")
    if args.attack == "load" and args.model != "dc":
        raise InputError("--attack load is defined on the DC model")
    tie = pairs(args.tie, "--tie")
    if len(tie) > 1:
        raise InputError("--tie takes one BUS=MW pair (the boundary bus)")
    require_buses(case, tie, "--tie")
    tie_bus, tie_mw = next(iter(tie.items())) if tie else (None, 0.0)
    out = run_audit(case, dfacts={r - 1: dx for r, dx in dfacts.items()}, attack=args.attack,
                    knowledge=args.knowledge, model=args.model, alpha=args.alpha,
                    trials=args.trials, seed=args.seed, sigma=args.sigma, targets=targets,
                    tie_bus=tie_bus, tie_mw=tie_mw, accuracy=args.accuracy, **given)
    if args.json:
        emit(out)
        return EXIT_OK
    dp = out["detection_probability"]
    angles = out["principal_angles_deg"]
    print(f"{case.name}: {args.model.upper()} residual audit, attack {args.attack}, attacker "
          f"knows {out['knowledge']}, D-FACTS {out['dfacts'] or 'none'}")
    print(f"  m = {out['m']} measurements, n = {out['n']} states, chi-squared dof "
          f"{out['dof']}, threshold {out['threshold']:.2f} (alpha {args.alpha})")
    print(f"  principal angles: {out['zero_angles']} of {len(angles)} are zero; largest "
          f"{max(angles) if angles else 0:.4f} deg")
    rise = out["residual_rise"]
    print(f"  residual rise lambda: mean {rise['mean']:.3f} (min {rise['min']:.3f}, max "
          f"{rise['max']:.3f}); attack energy ||W^1/2 c||^2 {out['attack_energy']:.3f}")
    print(f"  detection probability: theory (ncx2) {dp['theory']:.4f}, Monte Carlo "
          f"{dp['monte_carlo']:.4f} +- {dp['monte_carlo_stderr']:.4f} over {args.trials} trials")
    wc = out["worst_case"]
    print(f"  worst case in the attacker's column space: lambda {wc['lambda']:.3g}, detection "
          f"probability {wc['detection_probability']:.4f}")
    if "false_alarm_rate" in out:
        far = out["false_alarm_rate"]
        print(f"  false-alarm rate: theory {far['theory']:.4f}, Monte Carlo "
              f"{far['monte_carlo']:.4f}")
    return EXIT_OK


def add_parsers(sub) -> None:
    au = sub.add_parser(
        "audit", help="residual audit of stealthy FDI attacks under a D-FACTS perturbation",
        description="How much a D-FACTS perturbation exposes a false-data-injection attack to "
                    "the chi-squared bad-data test: principal angles between the attacker's and "
                    "the defender's Jacobian column spaces, the residual rise, and the "
                    "detection probability from the non-central chi-squared law beside a Monte "
                    "Carlo estimate that runs the WLS estimator on noisy attacked measurements.",
        epilog="Knowledge lag:K draws the K configurations before the current one as a seeded "
               "schedule on the same lines (each change uniform in [-|DX|, |DX|]). Example: "
               "brfed audit case30 --dfacts 10=0.2,15=-0.2 --knowledge base --json")
    au.add_argument("case", metavar="CASE")
    au.add_argument("--dfacts", metavar="BR=DX,...",
                    help="the defender's current D-FACTS changes (1-based branch row = dx/x0)")
    au.add_argument("--attack", choices=("none", "sparse", "stealthy", "load"),
                    default="stealthy",
                    help="none: false-alarm check; sparse: rho of the channels; stealthy: "
                         "c = H_att a with random angle shifts a (default); load: the "
                         "environment's load-level attack (every load --tau higher, --tie more "
                         "export, balanced at the reference bus; DC)")
    au.add_argument("--knowledge", default="base", metavar="base|lag:K|exact",
                    help="the configuration the attacker builds on (default base)")
    au.add_argument("--model", choices=("dc", "ac"), default="dc",
                    help="dc: z = H theta (default); ac: z = h(x), Gauss-Newton WLS")
    au.add_argument("--alpha", type=finite_float, default=0.01, help="test size (0.01)")
    au.add_argument("--trials", type=int, default=2000, help="Monte Carlo trials (2000)")
    au.add_argument("--seed", type=seed, default=0, help="random seed (0)")
    au.add_argument("--sigma", type=finite_float, default=None,
                    help="measurement standard deviation, p.u., every channel (DC default 0.01; "
                         "AC default per kind: 0.01 injections, 0.008 flows, 0.004 |V|)")
    au.add_argument("--scale", type=finite_float, default=None,
                    help="stealthy attack: std of the angle shift per bus, radians (0.02)")
    au.add_argument("--rho", type=finite_float, default=None,
                    help="sparse attack: fraction of channels attacked, in (0, 1] (0.1)")
    au.add_argument("--tau", type=finite_float, default=None,
                    help="load attack: believed-load change as a fraction of the load, "
                         "negative for lighter, in (-1, 10] (0.1)")
    au.add_argument("--tie", metavar="BUS=MW",
                    help="load attack: also fake MW more export at this boundary bus")
    au.add_argument("--accuracy", type=finite_float, default=None,
                    help="DC meters accurate to this fraction of their nominal reading (at "
                         "least 0.002 p.u.), as the environment's (0.01 there); instead of "
                         "--sigma")
    au.add_argument("--targets", metavar="BUS,...",
                    help="stealthy attack on these buses' states only (MATPOWER numbers)")
    au.add_argument("--json", action="store_true", help="print one JSON object")
    au.set_defaults(func=cmd_audit)
