"""State estimation and detection speed through the harness: DC WLS with reactances that change
every repetition (as in the environment, where the D-FACTS set-points move every step) against
textbook scipy and numpy solves of the same problem, AC WLS against pandapower's estimator on
the same measurements, and the detector and Kalman steps on their own.

    python benchmarks/bench_estimation.py --json benchmarks/results/bench_estimation.json

``dc_changing_x`` (the env's cost): repetition ``r`` moves 12 D-FACTS lines to ``x0 (1 + dx)``,
``dx ~ U(-0.2, 0.2)``, and measures the DC power flow of that configuration with noise
(sigma 0.01 p.u.); ours ``DCStateEstimator.set_reactance(x)`` + ``estimate(z)`` (new gain
matrix, dense Cholesky, one solve) on one object; peers, from the same sparse ``H(x)`` (our
measurement model's, built inside the timed call on both sides): ``scipy_splu`` (sparse
normal equations ``H'WH``, SuperLU) and ``numpy_lstsq`` (dense weighted least squares). The
estimated angles must agree to ``1e-9`` rad.

``ac`` (flat start, the estimator object kept): ours ``ACStateEstimator.estimate`` vs pandapower
``estimation.estimate(init="flat")``, both on noise-free measurements of the same AC power flow
(|V|, P and Q at every bus, P and Q at every branch's from end; pandapower fed one base kV and
the pi transformer model as in ``bench_powerflow``, and bus injections measured without the bus
shunts, which its ``res_bus`` counts as load but its estimator keeps in Ybus: with them its
estimate missed its own power flow by 0.0036 p.u. on case118), so both must return that state: the
complex voltages must agree to ``1e-5`` p.u. (estimator tolerances, not power flow ones).

``dc_fixed_x``, ``ac_warm``, ``kalman`` and ``detector_step`` have no peer: times alone.
"""

from __future__ import annotations

import argparse

import _pin  # noqa: F401  (thread variables before numpy)
import numpy as np
import scipy.sparse.linalg as spla
from _common import case_for, quiet, to_ppc, write
from harness import Contender, clean, interleave, machine, summary

from detection import (
    ACStateEstimator,
    DCStateEstimator,
    DetectorConfig,
    KalmanTracker,
    Meter,
    MultiStatDetector,
)
from gridopt import Network, run_ac_pf, run_dc_pf

N_DFACTS = 12


def dc_group(name: str, reps: int, seed: int) -> dict:
    case = case_for(name)
    net = Network(case)
    meter = Meter(net, model="dc", sigma=0.01)
    model = meter.model
    br_rows = np.flatnonzero(case.branch[:, 8] == 0)
    rows = net.branch_positions(br_rows[np.linspace(0, len(br_rows) - 1, N_DFACTS)
                                        .astype(int)])
    va_ref = float(np.deg2rad(case.bus[model.ref, 8]))
    w2 = 1.0 / meter.sigma ** 2
    w = 1.0 / meter.sigma

    def draw(rep: int) -> dict:
        rng = np.random.default_rng([seed, rep + 1000])
        x = net.x0.copy()
        x[rows] *= 1 + rng.uniform(-0.2, 0.2, N_DFACTS)
        theta = np.deg2rad(run_dc_pf(net, x=x).va_deg)
        meter.set_reactance(x)
        return {"x": x, "z": meter.measure(theta, rng)}

    est = DCStateEstimator(meter)

    def ours(d):
        est.set_reactance(d["x"])
        return est.estimate(d["z"]).state

    def splu(d):
        H = model.H(d["x"])
        zc = d["z"] - model.offset(d["x"], va_ref)
        G = (H.T @ H.multiply(w2[:, None])).tocsc()
        return spla.splu(G).solve(H.T @ (w2 * zc))

    def lstsq(d):
        H = model.H(d["x"])
        zc = d["z"] - model.offset(d["x"], va_ref)
        return np.linalg.lstsq(H.toarray() * w[:, None], w * zc, rcond=None)[0]

    res = interleave([Contender("ours", ours), Contender("scipy_splu", splu),
                      Contender("numpy_lstsq", lstsq)], draw, reps=reps, warmup=2,
                     compare=lambda a, b: float(np.max(np.abs(a - b))), tol=1e-9)
    print(f"{name} DC, reactances changing:\n{summary(res)}", flush=True)
    out = clean(res)
    out.update(m=meter.m, n=meter.n, factorizations=est.factorizations,
               means="new D-FACTS reactances and measurements every repetition")
    return out


def pandapower_measured(case, tol_pf: float = 1e-10):
    import pandapower as pp
    from pandapower.converter.pypower import from_ppc
    ppc = to_ppc(case)
    ppc["bus"][:, 9] = 100.0
    with np.errstate(all="ignore"):
        net = from_ppc(ppc, f_hz=60, validate_conversion=False)
    pp.runpp(net, trafo_model="pi", calculate_voltage_angles=True,
             tolerance_mva=tol_pf * case.base_mva, init="flat")
    rb = net.res_bus
    # res_bus counts a bus shunt's power with the bus's consumption, but the estimator's
    # injection model has the shunt in Ybus: measure the injection without it
    sh_p = net.res_shunt.p_mw.groupby(net.shunt.bus).sum() if len(net.shunt) else {}
    sh_q = net.res_shunt.q_mvar.groupby(net.shunt.bus).sum() if len(net.shunt) else {}
    for i in net.bus.index:
        pp.create_measurement(net, "v", "bus", rb.vm_pu[i], 0.004, i)
        pp.create_measurement(net, "p", "bus", rb.p_mw[i] - sh_p.get(i, 0.0), 1.0, i)
        pp.create_measurement(net, "q", "bus", rb.q_mvar[i] - sh_q.get(i, 0.0), 1.0, i)
    for k in net.line.index:
        pp.create_measurement(net, "p", "line", net.res_line.p_from_mw[k], 0.8, k, side="from")
        pp.create_measurement(net, "q", "line", net.res_line.q_from_mvar[k], 0.8, k,
                              side="from")
    for k in net.trafo.index:
        pp.create_measurement(net, "p", "trafo", net.res_trafo.p_hv_mw[k], 0.8, k, side="hv")
        pp.create_measurement(net, "q", "trafo", net.res_trafo.q_hv_mvar[k], 0.8, k,
                              side="hv")
    return net


def ac_group(name: str, reps: int) -> dict:
    import pandapower.estimation as ppest
    case = case_for(name)
    net = Network(case)
    pf = run_ac_pf(net, tol=1e-10)
    meter = Meter(net, model="ac")
    z = meter.true_values(pf.v)
    ac = ACStateEstimator(meter)
    first = ac.estimate(z)
    out: dict = {"m": meter.m, "n": meter.n, "iterations": first.iterations,
                 "means": "noise-free measurements of one AC power flow, flat start, "
                          "estimator objects kept"}
    contenders = [Contender("ours", lambda _: ac.estimate(z).voltage)]
    try:
        pnet = pandapower_measured(case)
        out["pandapower_measurements"] = int(len(pnet.measurement))

        def pp_run(_):
            ok = ppest.estimate(pnet, init="flat", tolerance=1e-8, maximum_iterations=20)
            if not (ok.get("success") if isinstance(ok, dict) else ok):
                return None
            rb = pnet.res_bus_est
            return rb.vm_pu.to_numpy() * np.exp(1j * np.deg2rad(rb.va_degree.to_numpy()))
        contenders.append(Contender("pandapower", pp_run))
    except Exception as exc:
        out["pandapower_error"] = f"{type(exc).__name__}: {exc}"[:300]

    def vdiff(a, b):
        return np.inf if b is None else float(np.max(np.abs(a - b)))
    res = interleave(contenders, lambda r: r, reps=reps, warmup=2, compare=vdiff, tol=1e-5)
    print(f"{name} AC:\n{summary(res)}", flush=True)
    out.update(clean(res))
    out["ours_vs_true_state"] = float(np.max(np.abs(first.voltage - pf.v)))
    z2 = meter.measure(pf.v, np.random.default_rng(1))
    warm = interleave([Contender("ours", lambda _: ac.estimate(z2, x0=first.state))],
                      lambda r: r, reps=reps, warmup=1)
    out["ac_warm_start"] = clean(warm)["contenders"]["ours"]
    return out


def alone(fn, reps: int) -> dict:
    return clean(interleave([Contender("ours", lambda _: fn())], lambda r: r, reps=reps,
                            warmup=2))["contenders"]["ours"]


def standalone(name: str, reps: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    case = case_for(name)
    net = Network(case)
    meter = Meter(net, model="dc", sigma=0.01)
    theta = np.deg2rad(run_dc_pf(net).va_deg)
    z = meter.measure(theta, rng)
    dc = DCStateEstimator(meter)
    out = {"dc_fixed_x": alone(lambda: dc.estimate(z), reps * 5)}
    kf = KalmanTracker(meter, q=1e-6)
    kf.reset(dc.estimate(z).state)
    out["kalman_step"] = alone(lambda: kf.step(z, H=dc.H, z0=dc.z0), reps)
    Z = np.array([meter.measure(theta, rng) for _ in range(200)])
    det = MultiStatDetector(meter.m, DetectorConfig(ae_epochs=30))
    det.calibrate(Z)
    out["detector_step"] = alone(lambda: det.step(z), reps * 5)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--reps", type=int, default=40)
    ap.add_argument("--cases", default="case30,case118")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    quiet()
    results = {"benchmark": "estimation", "machine": machine(), "cases": {}}
    for name in args.cases.split(","):
        results["cases"][name] = {"dc_changing_x": dc_group(name, args.reps, args.seed),
                                  "ac": ac_group(name, max(5, args.reps // 2)),
                                  **standalone(name, args.reps, args.seed)}
    write(args.json, results)


if __name__ == "__main__":
    main()
