"""The ``brfed`` command line: one command per user job.

Every sub-command prints a readable report, or with ``--json`` one JSON object on stdout whose
keys are a stable contract (documented in the README). Exit codes: 0 success, 2 bad input
(message on stderr), 3 the computation failed (an infeasible OPF, for instance; with
``--json`` the object then has ``"status"`` and ``"error"``).

Heavy modules are imported inside the sub-command that needs them, so ``brfed pf`` does not
pay for torch.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

EXIT_OK, EXIT_INPUT, EXIT_FAILED = 0, 2, 3


class InputError(Exception):
    """Bad command-line input: printed as ``brfed: error: ...`` with exit code 2."""


# ---------------------------------------------------------------------------- parsing helpers
def _pairs(text: str | None, what: str, key_type: type = int) -> dict:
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


def _load(case: str):
    from gridopt import load_case
    return load_case(case)


def _json_safe(obj: object) -> object:
    """JSON has no NaN or Infinity: they become null (e.g. an unconverged power flow)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _emit(obj: dict) -> None:
    json.dump(_json_safe(obj), sys.stdout, indent=None, allow_nan=False)
    sys.stdout.write("\n")


# ---------------------------------------------------------------------------- pf
def cmd_pf(args: argparse.Namespace) -> int:
    from gridopt import run_ac_pf

    case = _load(args.case)
    res = run_ac_pf(case, enforce_q_limits=args.enforce_q_limits, tol=args.tol,
                    max_iter=args.max_iter)
    if args.json:
        _emit({
            "case": case.name, "converged": bool(res.converged), "iterations": res.iterations,
            "mismatch": float(res.mismatch), "bus": res.bus.tolist(), "vm": res.vm.tolist(),
            "va_deg": res.va_deg.tolist(), "pg": res.pg.tolist(), "qg": res.qg.tolist(),
            "pf": res.pf.tolist(), "qf": res.qf.tolist(), "pt": res.pt.tolist(),
            "qt": res.qt.tolist(), "losses_mw": float(res.losses_mw),
            "slack_bus": res.slack_bus, "q_limited_gen_rows": (res.q_limited + 1).tolist(),
            "q_limit_infeasible": bool(res.q_limit_infeasible),
        })
    else:
        state = "converged" if res.converged else "DID NOT CONVERGE"
        print(f"{case.name}: AC power flow {state} in {res.iterations} iterations "
              f"(max mismatch {res.mismatch:.2e} p.u.), losses {res.losses_mw:.3f} MW")
        print(f"{'bus':>6} {'Vm (p.u.)':>10} {'Va (deg)':>10}")
        for b, vm, va in zip(res.bus, res.vm, res.va_deg):
            print(f"{b:>6d} {vm:>10.5f} {va:>10.4f}")
    return EXIT_OK if res.converged else EXIT_FAILED


# ---------------------------------------------------------------------------- opf
def cmd_opf(args: argparse.Namespace) -> int:
    from gridopt import BESUnit, DFactsLine
    from gridopt.errors import OPFError
    from gridopt.opf import FORMULATIONS

    case = _load(args.case)
    dfacts = _pairs(args.dfacts, "--dfacts")
    bes_set = _pairs(args.bes, "--bes")
    export = _pairs(args.export, "--export")
    if len(export) > 1:
        raise InputError("--export takes one BUS=MW pair (the boundary bus)")
    for row, dx in dfacts.items():
        if dx <= -1.0:
            raise InputError(f"--dfacts {row}={dx}: the reactance change must be > -1 (x > 0)")
    devices = [DFactsLine(row, dx_min=min(dx, 0.0), dx_max=max(dx, 0.0))
               for row, dx in dfacts.items()]
    units = [BESUnit(int(bus), e_mwh=args.bes_mwh, p_mw=args.bes_pmax) for bus in bes_set]
    boundary, export_mw = (next(iter(export.items())) if export else (None, 0.0))
    cls = FORMULATIONS[args.formulation]
    opf = cls(case, dfacts=devices, bes=units, boundary_bus=boundary, solver=args.solver,
              dt_h=args.dt)
    soc = [args.soc * u.e_mwh for u in units]
    try:
        res = opf.solve(dx=list(dfacts.values()) or None, bes_mw=list(bes_set.values()) or None,
                        soc_mwh=soc or None, export_mw=export_mw, islanded=args.islanded)
    except OPFError as exc:
        if args.json:
            _emit({"case": case.name, "status": getattr(exc, "status", "error"),
                   "error": str(exc), "family": getattr(exc, "family", None)})
        else:
            print(f"brfed opf: {exc}", file=sys.stderr)
        return EXIT_FAILED
    out = res.to_dict(arrays=True)
    out = {"case": case.name, "formulation": args.formulation, **out,
           "dfacts": {str(k): v for k, v in dfacts.items()}, "boundary_bus": boundary,
           "compile_time_s": opf.compiled.compile_time}
    if args.plot:
        from fedrl.plots import plot_opf
        out["plot"] = str(plot_opf(case, res, args.plot))
        if not args.json:
            print(f"wrote {out['plot']}")
    if args.json:
        _emit(out)
        return EXIT_OK
    _print_opf(case, res, args)
    return EXIT_OK


def _print_opf(case, res, args) -> None:
    ac = res.ac_check
    print(f"{case.name}: {args.formulation.upper()} OPF {res.status} with {res.solver} in "
          f"{res.solve_time_s * 1e3:.1f} ms ({res.iterations} iterations)")
    print(f"  operating cost {res.objective:.6f} $/h   penalties {res.penalty:.4f} $/h   "
          f"load shed {res.shed_total_mw:.3f} MW   line slack {res.line_slack_mw.sum():.3f} MW")
    print(f"  {'gen row':>7} {'bus':>5} {'Pg (MW)':>10}")
    for k, pg in enumerate(res.pg):
        print(f"  {k + 1:>7d} {int(case.gen[k, 0]):>5d} {pg:>10.3f}")
    if len(res.bes.bus):
        print(f"  {'BES bus':>7} {'asked':>8} {'dispatched':>10} {'moved':>8} {'SOC next':>9}")
        b = res.bes
        for i in range(len(b.bus)):
            print(f"  {b.bus[i]:>7d} {b.setpoint_mw[i]:>8.3f} {b.p_mw[i]:>10.3f} "
                  f"{b.deviation_mw[i]:>8.3f} {b.soc_next_mwh[i]:>9.3f}")
    if ac is not None:
        state = "converged" if ac.converged else f"DID NOT CONVERGE (mismatch {ac.mismatch:.2e})"
        print(f"  AC check: {state}; V in [{ac.vm_min:.4f}, {ac.vm_max:.4f}] p.u., max loading "
              f"{ac.max_loading_pct:.1f}%, losses {ac.losses_mw:.3f} MW, slack bus "
              f"{ac.slack_bus} moved {ac.slack_shift_mw:+.3f} MW")
        lo, hi = ac.v_band
        if ac.violations:
            print(f"  {len(ac.violations)} violation(s) of V in [{lo}, {hi}] p.u. or 100% "
                  "loading:")
            for v in ac.violations[:20]:
                print(f"    {v.kind:<13} {v.element:<11} {v.value:.4f} (limit {v.limit})")
            if len(ac.violations) > 20:
                print(f"    ... and {len(ac.violations) - 20} more (see --json)")
        else:
            print(f"  no violations of V in [{lo}, {hi}] p.u. or 100% loading")


# ---------------------------------------------------------------------------- audit
def cmd_audit(args: argparse.Namespace) -> int:
    from detection import run_audit

    case = _load(args.case)
    dfacts = _pairs(args.dfacts, "--dfacts")
    for row, dx in dfacts.items():
        if dx <= -1.0:
            raise InputError(f"--dfacts {row}={dx}: the reactance change must be > -1 (x > 0)")
    targets = None
    if args.targets:
        try:
            targets = [int(t) for t in args.targets.split(",") if t.strip()]
        except ValueError:
            raise InputError("--targets takes comma-separated bus numbers") from None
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
    tie = _pairs(args.tie, "--tie")
    if len(tie) > 1:
        raise InputError("--tie takes one BUS=MW pair (the boundary bus)")
    tie_bus, tie_mw = next(iter(tie.items())) if tie else (None, 0.0)
    out = run_audit(case, dfacts={r - 1: dx for r, dx in dfacts.items()}, attack=args.attack,
                    knowledge=args.knowledge, model=args.model, alpha=args.alpha,
                    trials=args.trials, seed=args.seed, sigma=args.sigma, scale=args.scale,
                    rho=args.rho, targets=targets, tau=args.tau, tie_bus=tie_bus,
                    tie_mw=tie_mw, accuracy=args.accuracy)
    if args.json:
        _emit(out)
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


# ---------------------------------------------------------------------------- simulate
def cmd_simulate(args: argparse.Namespace) -> int:
    from fedrl.env import make_env
    from fedrl.env.policies import make_policy, summarize

    if args.steps < 1:
        raise InputError("--steps must be >= 1")
    overrides = {}
    if args.warmup is not None:
        overrides["warmup_steps"] = args.warmup
    env = make_env(args.preset, seed=args.seed, **overrides)
    if not args.json:
        print(f"calibrating the detectors ({args.warmup or env.cluster.warmup_steps} warm-up "
              "steps) ...", file=sys.stderr)
    obs, _ = env.reset(seed=args.seed)
    policy = make_policy(args.policy, args.seed)
    agents = list(env.possible_agents)
    log: list[dict] = []
    infos: dict = {}
    episode = 0
    if not args.json:
        head = " ".join(f"{a:>26}" for a in agents)
        print(f"{'step':>4} {head}")
        print(f"{'':>4} " + " ".join(f"{'atk flg iso  imb MW  reward':>26}" for _ in agents))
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
            print(f"{t:>4} " + " ".join(f"{c:>26}" for c in cells))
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
        _emit(out)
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
    print(f"islanding: {st['events']} events ({st['open_events']} still open), "
          f"{st['attack_triggered_fraction']:.0%} during an attack, median duration "
          f"{st['median_duration']:.0f} steps, shed {st['shed_energy_mwh']:.3f} MWh")
    if args.plot:
        print(f"wrote {out['plot']}")
    return EXIT_OK


# ---------------------------------------------------------------------------- privacy
def cmd_privacy(args: argparse.Namespace) -> int:
    from fedrl.privacy import cumulative_epsilon

    if args.sigma <= 0 or args.clip <= 0:
        raise InputError("--sigma and --clip must be positive")
    if args.rounds < 1:
        raise InputError("--rounds must be >= 1")
    if not 0 < args.delta < 1:
        raise InputError("--delta must be in (0, 1)")
    eps, edge = cumulative_epsilon(args.sigma, args.clip, args.rounds, args.delta)
    out = {"epsilon": eps, "delta": args.delta, "sigma": args.sigma, "clip": args.clip,
           "noise_multiplier": args.sigma / args.clip, "rounds": args.rounds,
           "sample_rate": 1.0, "accountant": "opacus.accountants.RDPAccountant",
           "optimal_order_at_edge": edge}
    if args.json:
        _emit(out)
    else:
        print(f"{args.rounds} rounds of the Gaussian mechanism, noise multiplier "
              f"{out['noise_multiplier']:.4g} (sigma {args.sigma:g} / C {args.clip:g}), full "
              f"participation: ({eps:.4g}, {args.delta:g})-DP (Opacus RDP accountant)")
        if edge:
            print("note: the optimal Renyi order is the smallest tried; the noise is too "
                  "small for a meaningful guarantee")
    return EXIT_OK


# ---------------------------------------------------------------------------- study
def cmd_study(args: argparse.Namespace) -> int:
    from fedrl.studies import byzantine_study, plot_byzantine

    try:
        out = byzantine_study(dim=args.dim, clients=args.clients, byzantine=args.byzantine,
                              seeds=args.seeds, spread=args.spread, seed=args.seed)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    plot = args.plot or (str(Path(args.json).with_suffix(".png")) if args.json else None)
    if plot:
        out["plot"] = str(plot_byzantine(out, plot))
    if args.json:
        Path(args.json).write_text(json.dumps(_json_safe(out), indent=2) + "\n")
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


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="brfed",
        description="BR-FedMAPPO toolkit: power flow, OPF with moving-target defence, "
                    "FDI detection audits and federated MAPPO training for cyber-secure "
                    "interconnected microgrids.",
        epilog="CASE is a bundled case (case30, case118) or a path to a MATPOWER .m file. "
               "Run 'brfed COMMAND --help' for each command's options.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    pf = sub.add_parser("pf", help="AC power flow (Newton-Raphson), MATPOWER runpf defaults",
                        description="AC power flow with MATPOWER's runpf defaults: start from "
                                    "the case's voltages, generator set-points from the case, "
                                    "no Q-limit enforcement unless asked.")
    pf.add_argument("case", metavar="CASE")
    pf.add_argument("--json", action="store_true", help="print one JSON object")
    pf.add_argument("--enforce-q-limits", action="store_true",
                    help="convert generators that hit a Q limit to PQ and re-solve")
    pf.add_argument("--tol", type=float, default=1e-8, help="max mismatch, p.u. (1e-8)")
    pf.add_argument("--max-iter", type=int, default=10, help="Newton iterations (10)")
    pf.set_defaults(func=cmd_pf)

    op = sub.add_parser(
        "opf", help="single-step OPF with MTD set-points, AC-checked",
        description="Solve one OPF with moving-target-defence set-points (D-FACTS reactances, "
                    "BES set-points, a boundary export, islanding) and check the dispatch with "
                    "an AC power flow. Shedding and line overloads are soft (priced); the "
                    "result shows them.",
        epilog="Example: brfed opf case30 --dfacts 10=0.1,15=-0.2 --bes 10=1.5 --export 22=5")
    op.add_argument("case", metavar="CASE")
    op.add_argument("--formulation", choices=("dc", "socp"), default="dc",
                    help="dc (B-theta QP) or socp (Jabr W-space relaxation); default dc")
    op.add_argument("--solver", default=None,
                    help="cvxpy solver name (default OSQP for dc, CLARABEL for socp)")
    op.add_argument("--dfacts", metavar="BR=DX,...",
                    help="D-FACTS changes: BR the 1-based branch row, DX the reactance change "
                         "as a fraction of x0 (x = x0 (1 + DX))")
    op.add_argument("--bes", metavar="BUS=MW,...",
                    help="BES units at these buses with set-points in MW (+ discharge)")
    op.add_argument("--bes-mwh", type=float, default=10.0, help="BES energy rating, MWh (10)")
    op.add_argument("--bes-pmax", type=float, default=3.0, help="BES power limit, MW (3)")
    op.add_argument("--soc", type=float, default=0.5,
                    help="BES state of charge at the start, fraction of rating (0.5)")
    op.add_argument("--dt", type=float, default=0.5, help="step length in hours (0.5)")
    op.add_argument("--export", metavar="BUS=MW",
                    help="net export at the boundary bus, MW (a load there; negative imports)")
    op.add_argument("--islanded", action="store_true",
                    help="upstream grid unavailable: no import at the slack bus")
    op.add_argument("--plot", metavar="PNG",
                    help="draw the AC check's voltage profile and branch loadings to this file")
    op.add_argument("--json", action="store_true", help="print one JSON object")
    op.set_defaults(func=cmd_opf)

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
    au.add_argument("--alpha", type=float, default=0.01, help="test size (0.01)")
    au.add_argument("--trials", type=int, default=2000, help="Monte Carlo trials (2000)")
    au.add_argument("--seed", type=int, default=0, help="random seed (0)")
    au.add_argument("--sigma", type=float, default=None,
                    help="measurement standard deviation, p.u., every channel (DC default 0.01; "
                         "AC default per kind: 0.01 injections, 0.008 flows, 0.004 |V|)")
    au.add_argument("--scale", type=float, default=0.02,
                    help="stealthy attack: std of the angle shift per bus, radians (0.02)")
    au.add_argument("--rho", type=float, default=0.1,
                    help="sparse attack: fraction of channels attacked (0.1)")
    au.add_argument("--tau", type=float, default=0.1,
                    help="load attack: believed-load change as a fraction of the load, "
                         "negative for lighter (0.1)")
    au.add_argument("--tie", metavar="BUS=MW",
                    help="load attack: also fake MW more export at this boundary bus")
    au.add_argument("--accuracy", type=float, default=None,
                    help="DC meters accurate to this fraction of their nominal reading (at "
                         "least 0.002 p.u.), as the environment's (0.01 there); instead of "
                         "--sigma")
    au.add_argument("--targets", metavar="BUS,...",
                    help="stealthy attack on these buses' states only (MATPOWER numbers)")
    au.add_argument("--json", action="store_true", help="print one JSON object")
    au.set_defaults(func=cmd_audit)

    si = sub.add_parser(
        "simulate", help="run the microgrid cluster under attack with a scripted policy",
        description="Run the PettingZoo cluster environment with a scripted policy under FDI "
                    "attack bursts: a per-step table of attacks, detector flags, islanding, "
                    "the import imbalance and rewards, then detection metrics, costs and "
                    "islanding statistics per microgrid.",
        epilog="Policies: zero (no action, no MTD), max_mtd (every D-FACTS device at +-20 %% "
               "with random signs every step), random (uniform over the action spaces), "
               "eta_rule (maximal MTD while the anomaly score exceeds 0.2, islanding while it "
               "exceeds 0.5), oracle_island / oracle_island_mtd (island exactly during "
               "attacks, reading the attack schedule: an upper bound), island_always.")
    si.add_argument("--preset", choices=("ieee30", "ieee118"), default="ieee30")
    si.add_argument("--steps", type=int, default=96, help="steps to run (96 = two days)")
    from fedrl.env.policies import POLICIES
    si.add_argument("--policy", choices=POLICIES, default="zero")
    si.add_argument("--seed", type=int, default=0)
    si.add_argument("--warmup", type=int, default=None,
                    help="detector calibration steps (default: the preset's, 200 / 280)")
    si.add_argument("--plot", metavar="PNG",
                    help="draw voltages, costs, attacks, flags and islanding to this file")
    si.add_argument("--json", action="store_true", help="print one JSON object (with the log)")
    si.set_defaults(func=cmd_simulate)

    pr = sub.add_parser(
        "privacy", help="cumulative (epsilon, delta) of DP-noised federation rounds",
        description="The privacy spent by R federation rounds in which every client clips its "
                    "encoder update to L2 norm C and adds N(0, sigma^2 I) (eq:dp_clip), all "
                    "clients taking part every round: Opacus' Renyi-DP accountant with noise "
                    "multiplier sigma / C and sample rate 1.")
    pr.add_argument("--sigma", type=float, required=True,
                    help="absolute noise standard deviation of eq:dp_clip")
    pr.add_argument("--clip", type=float, required=True, help="clipping norm C")
    pr.add_argument("--rounds", type=int, required=True, help="federation rounds R")
    pr.add_argument("--delta", type=float, default=1e-5, help="target delta (1e-5)")
    pr.add_argument("--json", action="store_true", help="print one JSON object")
    pr.set_defaults(func=cmd_privacy)

    st = sub.add_parser("study", help="the paper's studies that need no training",
                        description="Studies of the paper. byzantine: the robustness of the "
                                    "aggregation rules on synthetic updates (fig:bzt).")
    st_sub = st.add_subparsers(dest="study", metavar="STUDY", required=True)
    bz = st_sub.add_parser(
        "byzantine", help="aggregation rules under Byzantine clients (synthetic updates)",
        description="Honest updates around a common mean, one or more Byzantine clients under "
                    "each attack (scaled, gaussian, sign_flip, alie, ipm, score_lying); per "
                    "rule the aggregation error ||agg - mean(honest)||, each attack's deviation "
                    "relative to the benign update norm, and each rule's error reduction "
                    "relative to FedAvg; a bar chart.")
    bz.add_argument("--dim", type=int, default=1000, help="update dimension (1000)")
    bz.add_argument("--clients", type=int, default=4, help="clients M (4)")
    bz.add_argument("--byzantine", type=int, default=1, help="Byzantine clients (1)")
    bz.add_argument("--seeds", type=int, default=20, help="repetitions (20)")
    bz.add_argument("--spread", type=float, default=0.3,
                    help="honest noise norm relative to the mean update norm (0.3)")
    bz.add_argument("--seed", type=int, default=0)
    bz.add_argument("--json", metavar="PATH", help="write the results to this JSON file")
    bz.add_argument("--plot", metavar="PNG",
                    help="bar chart (default: beside --json, with a .png suffix)")
    bz.set_defaults(func=cmd_study)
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


if __name__ == "__main__":
    sys.exit(main())
