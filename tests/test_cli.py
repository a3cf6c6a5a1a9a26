"""The brfed command line: the JSON contract of pf and opf, help, exit codes, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import fresh_python

from fedrl.cli import main
from gridopt import load_case


def run(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:            # argparse's own refusals (one line, exit 2)
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def brfed(*argv, **kwargs) -> subprocess.CompletedProcess:
    """``brfed ARGV`` in a fresh interpreter (what a shell user gets: real stdout, fd 1)."""
    return subprocess.run([sys.executable, "-m", "fedrl.cli", *argv], capture_output=True,
                          text=True, timeout=300, **kwargs)


def test_pf_json_contract(capsys):
    from conftest import to_ppc
    from pypower.api import ppoption, runpf
    code, out, _ = run(capsys, "pf", "case30", "--json")
    assert code == 0
    data = json.loads(out)
    for key in ("converged", "iterations", "bus", "vm", "va_deg"):
        assert key in data
    # the peer on the same numbers, not our own library call
    ref, ok = runpf(to_ppc(load_case("case30")), ppoption(VERBOSE=0, OUT_ALL=0))
    assert ok and data["converged"] is True and data["bus"] == list(range(1, 31))
    assert np.allclose(data["vm"], ref["bus"][:, 7], atol=1e-8)
    assert np.allclose(data["va_deg"], ref["bus"][:, 8], atol=1e-6)


def test_pf_generator_and_branch_tables_agree_with_pypower(capsys):
    """The gen table (Q limits, the generators outside them flagged) and the branch table
    (from-to, both ends' P/Q) against pypower's runpf on case118 without Q-limit enforcement."""
    from conftest import to_ppc
    from pypower.api import ppoption, runpf
    case = load_case("case118")
    code, out, _ = run(capsys, "pf", "case118", "--json")
    data = json.loads(out)
    ref, ok = runpf(to_ppc(case), ppoption(VERBOSE=0, OUT_ALL=0))
    g, b = data["gen"], data["branch"]
    assert code == 0 and ok
    assert g["bus"] == ref["gen"][:, 0].astype(int).tolist()
    assert np.allclose(g["qg_mvar"], ref["gen"][:, 2], atol=1e-5)
    assert g["qmax_mvar"] == ref["gen"][:, 3].tolist()
    assert g["qmin_mvar"] == ref["gen"][:, 4].tolist()
    outside = np.flatnonzero((ref["gen"][:, 2] > ref["gen"][:, 3] + 1e-4)
                             | (ref["gen"][:, 2] < ref["gen"][:, 4] - 1e-4)) + 1
    assert g["q_flagged_rows"] == outside.tolist() and outside.size == 6
    assert {g["flag"][r - 1] for r in outside} <= {"above_qmax", "below_qmin"}
    assert b["from_bus"] == ref["branch"][:, 0].astype(int).tolist()
    assert b["to_bus"] == ref["branch"][:, 1].astype(int).tolist()
    for key, col in (("pf_mw", 13), ("qf_mvar", 14), ("pt_mw", 15), ("qt_mvar", 16)):
        assert np.allclose(b[key], ref["branch"][:, col], atol=1e-5), key
    assert all(x is None for x in b["loading_pct"])          # case118: rateA = 0
    # enforced: the same rows held at their limit, said so in the table
    code, out, _ = run(capsys, "pf", "case118", "--enforce-q-limits")
    assert code == 0 and "6 generator(s) held at a Q limit: rows 9, 15, 16, 43, 46, 48" in out
    assert out.count("Q-limited at Q") == 6
    code, out, _ = run(capsys, "pf", "case118")
    assert "6 generator(s) outside their Q limits" in out and out.count("BELOW QMIN") \
        + out.count("ABOVE QMAX") == 6 and "no thermal ratings" in out
    # case30 is rated: loading per branch, both in text and JSON
    code, out, _ = run(capsys, "pf", "case30", "--json")
    b = json.loads(out)["branch"]
    c30 = load_case("case30")
    sf = np.hypot(b["pf_mw"], b["qf_mvar"])
    st = np.hypot(b["pt_mw"], b["qt_mvar"])
    assert np.allclose(b["loading_pct"], 100 * np.maximum(sf, st) / c30.branch[:, 5])
    code, out, _ = run(capsys, "pf", "case30")
    assert "   10     6     8 " in out and "108.8%" in out


def test_pf_accepts_a_path_and_prints_a_table(capsys, tmp_path):
    from gridopt import write_matpower
    path = tmp_path / "mine.m"
    write_matpower(load_case("case30"), path)
    code, out, _ = run(capsys, "pf", str(path))
    assert code == 0 and "converged" in out and "Vm (p.u.)" in out


def test_opf_json_contract_with_every_mtd_option(capsys):
    code, out, _ = run(capsys, "opf", "case30", "--dfacts", "10=0.1,15=-0.2", "--bes",
                       "10=1.5,20=-1", "--export", "22=5", "--json")
    assert code == 0
    data = json.loads(out)
    for key in ("status", "objective", "pg", "shed_mw", "ac_check"):
        assert key in data
    for key in ("converged", "vm_min", "vm_max", "max_loading_pct", "losses_mw", "violations"):
        assert key in data["ac_check"]
    assert data["status"] == "optimal" and len(data["pg"]) == 6
    assert data["bes"]["p_mw"] == pytest.approx([1.5, -1.0])
    assert data["export_mw"] == 5.0 and data["boundary_bus"] == 22


def test_opf_echoes_the_set_points_and_the_no_mtd_reference(capsys):
    argv = ["opf", "case30", "--dfacts", "10=0.1,15=-0.2", "--bes", "10=1.5", "--export", "22=5"]
    code, out, _ = run(capsys, *argv, "--json")
    data = json.loads(out)
    sp = data["setpoints"]
    assert code == 0 and [(d["branch"], d["from_bus"], d["to_bus"]) for d in sp["dfacts"]] \
        == [(10, 6, 8), (15, 4, 12)]
    assert sp["dfacts"][0]["x"] == pytest.approx(0.04 * 1.1)
    assert sp["bes"] == [{"bus": 10, "setpoint_mw": 1.5, "soc_mwh": 5.0, "e_mwh": 10.0,
                          "p_max_mw": 3.0}]
    assert sp["export"] == {"bus": 22, "mw": 5.0} and sp["islanded"] is False
    # the reference is the same OPF without D-FACTS changes and with the BES idle
    _, ref_out, _ = run(capsys, "opf", "case30", "--dfacts", "10=0,15=0", "--bes", "10=0",
                        "--export", "22=5", "--json")
    plain = json.loads(ref_out)
    ref = data["reference"]
    assert ref["solved"] and ref["objective"] == pytest.approx(plain["objective"], rel=1e-6)
    assert ref["mtd_cost"] == pytest.approx(data["objective"] - ref["objective"])
    assert ref["mtd_total_cost"] == pytest.approx(data["total_cost"] - ref["total_cost"])
    code, out, _ = run(capsys, *argv)
    assert code == 0
    for text in ("10     6     8    0.04000   +0.100    0.04400", "BES at bus 10: set-point "
                 "+1.500 MW", "export: +5.000 MW at bus 22; grid-connected",
                 f"no-MTD reference (D-FACTS at x0, BES idle; same loads, export, SOC) "
                 f"{ref['objective']:.6f} $/h: MTD costs {ref['mtd_cost']:+.6f} $/h"):
        assert text in out, text
    # without MTD set-points no second solve: the dispatch is its own reference
    code, out, _ = run(capsys, "opf", "case30", "--json")
    ref = json.loads(out)["reference"]
    assert not ref["solved"] and ref["mtd_cost"] == 0.0
    code, out, _ = run(capsys, "opf", "case30", "--islanded")
    assert "D-FACTS: none" in out and "export: none; islanded" in out and "MTD cost 0" in out


def test_opf_islanded_socp(capsys):
    code, out, _ = run(capsys, "opf", "case30", "--formulation", "socp", "--islanded", "--json")
    data = json.loads(out)
    assert code == 0 and data["islanded"] and data["pg"][0] == pytest.approx(0, abs=1e-6)
    assert data["solver"] == "CLARABEL" and data["ac_check"]["slack_bus"] != 1


def test_opf_human_report(capsys):
    code, out, _ = run(capsys, "opf", "case118", "--dfacts", "7=0.2")
    assert code == 0 and "AC check" in out and "operating cost" in out
    # case118 has no rateA: said so, not "max loading nan%"
    assert "no thermal ratings" in out and "nan" not in out and "100% loading" not in out
    code, out, _ = run(capsys, "opf", "case30")
    assert code == 0 and "max loading" in out and "no thermal ratings" not in out


@pytest.mark.parametrize("argv, words", [
    (["opf", "case30", "--dfacts", "10:0.1"], "KEY=VALUE"),
    (["opf", "case30", "--dfacts", "999=0.1"], "does not exist"),
    (["opf", "case30", "--dfacts", "10=-1.5"], "must be > -1"),
    (["opf", "case30", "--bes", "99=1"], "bus 99"),
    (["opf", "case30", "--export", "22=1,21=2"], "one BUS=MW"),
    (["opf", "nosuchcase"], "bundled cases"),
    (["pf", "/no/such/file.m"], "no such case file"),
    (["opf", "case30", "--solver", "NOPE"], "not installed"),
])
def test_bad_input_exits_2_with_a_message(capsys, argv, words):
    code, _, err = run(capsys, *argv)
    assert code == 2 and words in err


def test_opf_checks_the_case_bus_limits_unless_a_band_is_given(capsys):
    """case30's VMAX is 1.1 at some buses and 1.05 at others: the AC check uses each bus's own
    limits by default, and --v-band one band for every bus."""
    case = load_case("case30")
    code, out, _ = run(capsys, "opf", "case30", "--json")
    ac = json.loads(out)["ac_check"]
    assert code == 0 and ac["v_band"] is None and ac["v_limits"] == "case"
    assert ac["vmin_limit"] == pytest.approx(case.bus[:, 12].tolist())
    assert ac["vmax_limit"] == pytest.approx(case.bus[:, 11].tolist())
    code, out, _ = run(capsys, "opf", "case30", "--v-band", "0.99,1.01", "--json")
    ac = json.loads(out)["ac_check"]
    assert code == 0 and ac["v_band"] == [0.99, 1.01] and ac["v_limits"] == "band"
    low = {v["element"] for v in ac["violations"] if v["kind"] == "voltage_low"}
    vm = np.array(ac["vm"])
    assert low == {f"bus {b}" for b in case.bus_numbers[vm < 0.99]} and low
    assert all(v["limit"] == 0.99 for v in ac["violations"] if v["kind"] == "voltage_low")
    code, out, _ = run(capsys, "opf", "case30", "--v-band", "0.99,1.01")
    assert code == 0 and "violation(s) of V in [0.99, 1.01] p.u." in out
    code, out, _ = run(capsys, "opf", "case30")
    assert "the case's per-bus VMIN/VMAX (VMIN 0.95, VMAX 1.05-1.1 p.u.)" in out


def test_failed_opf_exits_3_with_json(capsys, tmp_path):
    from gridopt import write_matpower
    case = load_case("case30")
    case.gen[:, 9] = case.gen[:, 8] * 0.9
    path = tmp_path / "overgen.m"
    write_matpower(case, path)
    code, out, _ = run(capsys, "opf", str(path), "--json")
    data = json.loads(out)
    assert code == 3 and data["family"] == "generator limits" and "error" in data


def test_help_explains_every_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "pf" in out and "opf" in out
    with pytest.raises(SystemExit):
        main(["opf", "--help"])
    out = capsys.readouterr().out
    assert "--dfacts" in out and "fraction of x0" in out


def test_opf_plot_writes_a_png(capsys, tmp_path):
    path = tmp_path / "opf.png"
    code, out, _ = run(capsys, "opf", "case30", "--plot", str(path), "--json")
    assert code == 0 and json.loads(out)["plot"] == str(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_opf_plot_of_a_case_without_ratings_says_so(capsys, tmp_path, monkeypatch):
    import matplotlib.axes
    said = []
    original = matplotlib.axes.Axes.text

    def text(self, x, y, s, *args, **kwargs):
        said.append(s)
        return original(self, x, y, s, *args, **kwargs)
    monkeypatch.setattr(matplotlib.axes.Axes, "text", text)
    path = tmp_path / "opf118.png"
    code, _, _ = run(capsys, "opf", "case118", "--plot", str(path), "--json")
    assert code == 0 and path.stat().st_size > 10_000
    assert any("no thermal ratings" in s for s in said)


def test_pf_json_survives_an_unconverged_solve(capsys, tmp_path):
    from gridopt import write_matpower
    case = load_case("case30")
    case.bus[:, 2:4] *= 6
    path = tmp_path / "heavy.m"
    write_matpower(case, path)
    code, out, _ = run(capsys, "pf", str(path), "--json")
    data = json.loads(out)
    assert code == 3 and data["converged"] is False


def test_audit_json_contract(capsys):
    code, out, _ = run(capsys, "audit", "case30", "--dfacts", "10=0.2,15=-0.2", "--knowledge",
                       "base", "--trials", "500", "--json")
    assert code == 0
    d = json.loads(out)
    for key in ("dof", "threshold", "principal_angles_deg", "detection_probability"):
        assert key in d
    assert set(d["detection_probability"]) >= {"theory", "monte_carlo"}
    angles = d["principal_angles_deg"]
    assert angles == sorted(angles) and len(angles) == d["n"] == 29
    assert d["dof"] == 71 - 29


def test_audit_without_attack_reports_the_false_alarm_rate(capsys):
    code, out, _ = run(capsys, "audit", "case30", "--attack", "none", "--trials", "500",
                       "--alpha", "0.05", "--json")
    d = json.loads(out)
    assert code == 0 and d["false_alarm_rate"]["theory"] == pytest.approx(0.05)


def test_audit_human_report_and_ac_model(capsys):
    code, out, _ = run(capsys, "audit", "case30", "--dfacts", "10=0.2", "--model", "ac",
                       "--knowledge", "lag:2", "--trials", "50")
    assert code == 0 and "principal angles" in out and "Monte Carlo" in out


@pytest.mark.parametrize("argv, words", [
    (["audit", "case30", "--knowledge", "oracle"], "not one of"),
    (["audit", "case30", "--alpha", "1.5"], "alpha"),
    (["audit", "case30", "--dfacts", "500=0.1"], "does not exist"),
    (["audit", "case30", "--targets", "a,b"], "bus numbers"),
    (["audit", "case30", "--targets", "1"], "reference bus"),
])
def test_audit_bad_input(capsys, argv, words):
    code, _, err = run(capsys, *argv)
    assert code == 2 and words in err


def test_simulate_json_contract(capsys):
    code, out, err = run(capsys, "simulate", "--steps", "6", "--warmup", "30", "--policy",
                         "max_mtd", "--json")
    assert code == 0
    d = json.loads(out)
    assert d["policy"] == "max_mtd" and len(d["log"]) == 6
    for key in ("mean_reward", "step_recall", "stealthy_burst_recall", "fpr", "eta_q",
                "mean_abs_imbalance_mw", "shed_mwh", "mtd_effort"):
        assert key in d["metrics"]["mean"] and key in d["metrics"]["mg_1"]
    assert d["metrics"]["mean"]["mtd_effort"] == pytest.approx(1.0)    # every device at 20 %
    mgs = [k for k in d["metrics"] if k != "mean"]
    assert d["metrics"]["mean"]["confusion"] == {
        k: sum(d["metrics"][a]["confusion"][k] for a in mgs) for k in ("tp", "fp", "fn", "tn")}
    assert {"events", "open_events"} <= set(d["islanding"])


def test_simulate_progress_bars_and_open_islanding_events(capsys):
    """A bar with ETA on stderr during the warm-up and the run (off with --quiet); microgrids
    still islanded when the run stops are events in the summary, not "no events"."""
    argv = ("simulate", "--steps", "3", "--warmup", "20", "--policy", "island_always")
    code, out, err = run(capsys, *argv)
    assert code == 0
    assert "calibrating the detectors" in err and "simulating" in err and "/3 [" in err
    assert "<" in err.split("simulating")[-1]                  # tqdm's elapsed<remaining
    rows = [line for line in out.splitlines() if line[:4].strip().isdigit()]
    assert len(rows) == 3 and all(line.count(" I ") == 4 for line in rows)
    assert "islanding: 4 events (4 still open), " in out and "no events" not in out
    code, quiet_out, err = run(capsys, *argv, "--quiet")
    assert code == 0 and err == "" and quiet_out == out


def test_simulate_refuses_an_unwritable_plot_before_calibrating(capsys, tmp_path):
    code, _, err = run(capsys, "simulate", "--plot", str(tmp_path / "no" / "such" / "x.png"))
    assert code == 2 and "--plot" in err and "does not exist" in err


# ---------------------------------------------------------------------------- issue 12: bad input
@pytest.mark.parametrize("argv, words", [
    (["opf", "case30", "--bes", "10=1e9"], "--bes 10=1e+09: the BES set-point is outside the "
                                           "battery's range [-3, 3] MW"),
    (["opf", "case30", "--bes", "10=-3.5", "--bes-pmax", "3"], "range [-3, 3] MW"),
    (["opf", "case30", "--dt", "0"], "--dt must be a finite number > 0"),
    (["opf", "case30", "--dt", "-1", "--bes", "10=1"], "--dt must be a finite number > 0"),
    (["opf", "case30", "--soc", "1.5"], "--soc must be a fraction in [0, 1]"),
    (["opf", "case30", "--bes-mwh", "inf"], "argument --bes-mwh: must be a finite number"),
    (["privacy", "--sigma", "nan", "--clip", "1", "--rounds", "10"],
     "argument --sigma: must be a finite"),
    (["privacy", "--sigma", "inf", "--clip", "1", "--rounds", "10"],
     "argument --sigma: must be a finite"),
    (["pf", "case30", "--tol", "-1"], "--tol must be a finite number > 0"),
    (["pf", "case30", "--tol", "nan"], "--tol"),
    (["pf", "case30", "--max-iter", "0"], "--max-iter must be >= 1"),
    (["pf", "case30", "--max-iter", "-5"], "--max-iter must be >= 1"),
    (["pf", "case30", "--max-iter", str(10 ** 20)], "--max-iter must be <= 1000000"),
    (["privacy", "--sigma", "1e-300", "--clip", "1", "--rounds", "1"],
     "--sigma 1e-300 / --clip 1: the noise multiplier"),
    (["opf", "case30", "--bes", "10=0.1,,15=0.2"], "--bes 10=0.1,,15=0.2: an empty item"),
    (["opf", "case30", "--dfacts", "10=nan"], "--dfacts: '10=nan'"),
    (["opf", "case30", "--formulation", "socp", "--solver", "OSQP"],
     "'OSQP' cannot solve this problem; installed solvers that can: CLARABEL"),
    (["opf", "case30", "--v-band", "1.06,0.94"], "argument --v-band: '1.06,0.94': need 0 < LO"),
    (["opf", "case30", "--v-band", "0,1.05"], "argument --v-band: '0,1.05': need 0 < LO"),
    (["opf", "case30", "--v-band", "0.9,inf"], "argument --v-band: must be a finite number"),
    (["opf", "case30", "--v-band", "0.95"], "argument --v-band: '0.95' is not of the form LO,HI"),
    (["opf", "case30", "--v-band", "0.9,1.1,1.2"], "argument --v-band"),
    (["opf", "case30", "--v-band", "low,high"], "argument --v-band: 'low' is not a number"),
    (["simulate", "--warmup", "0"], "--warmup must be >= 20"),
    (["simulate", "--warmup", "-3"], "--warmup must be >= 20"),
    (["simulate", "--warmup", "5"], "--warmup must be >= 20"),
    (["simulate", "--seed", "-1"], "argument --seed: a seed must be an integer >= 0"),
    (["audit", "case30", "--seed", "-1"], "argument --seed"),
    (["audit", "case30", "--scale", "-1"], "--scale must be >= 0"),
    # a full-rank gain matrix that cannot be factorised: not "buses  are not determined"
    (["audit", "case30", "--dfacts", "10=-0.9999999999"], "numerically singular"),
    (["audit", "case30", "--sigma", "1e-300"], "the weights 1/sigma^2 overflow"),
    (["study", "detection", "--jobs", "0"], "--jobs must be >= 1"),
    # an output folder nothing can be written to (os.access says yes to root), before any run
    (["study", "detection", "--root", "/proc/brfed", "--seeds", "1"], "--root /proc/brfed"),
    (["study", "aggregation", "--presets", "ieee30,,ieee118", "--dry-run"], "an empty item"),
    (["study", "byzantine", "--dry-run"], "--dry-run applies with --training"),
    (["study", "byzantine", "--spread", "-1"], "--spread must be >= 0"),
    (["study", "byzantine", "--dim", "0"], "--dim must be >= 1"),
    (["audit", "case30", "--targets", "1,,2"], "--targets 1,,2: an empty item"),
    (["audit", "case30", "--targets", ","], "--targets ,: an empty item"),
    (["audit", "case30", "--targets", "99"], "--targets: bus 99 is not in case30"),
    (["audit", "case30", "--attack", "load", "--tau", "1e300"], "--tau must be in (-1, 10]"),
    (["audit", "case30", "--attack", "load", "--tau", "-2"], "--tau must be in (-1, 10]"),
    (["audit", "case30", "--tau", "0.2"], "--tau applies to --attack load only"),
    (["audit", "case30", "--attack", "sparse", "--rho", "2"], "--rho must be in (0, 1]"),
    (["opf", "case30", "--dfacts", "999=0.1"], "--dfacts: branch row 999 does not exist"),
    (["opf", "case30", "--export", "999=5"], "--export: bus 999 is not in case30"),
])
def test_bad_input_is_one_line_naming_the_option_and_nothing_is_written(capsys, argv, words):
    code, out, err = run(capsys, *argv)
    assert code == 2 and words in err, err
    assert out == "" and err.count("\n") == 1 and "Traceback" not in err


def test_the_scipy_solver_is_not_offered_for_a_qp(capsys):
    from gridopt.opf.compiled import _installed_solvers
    if "SCIPY" not in _installed_solvers():
        pytest.skip("SCIPY is not installed")
    code, _, err = run(capsys, "opf", "case30", "--solver", "SCIPY")
    assert code == 2 and "cannot solve" in err and "SCIPY" not in err.split("can:")[1]


def test_messages_name_a_bundled_case_not_its_install_path(capsys):
    code, _, err = run(capsys, "opf", "case30", "--bes", "99=1")
    assert code == 2 and "--bes: bus 99 is not in case30" in err
    assert "/" not in err


@pytest.mark.parametrize("make", ["missing folder", "folder is a file", "path is a folder"])
@pytest.mark.parametrize("argv, option", [
    (["opf", "case30", "--json", "--plot"], "--plot"),
    (["simulate", "--steps", "1", "--plot"], "--plot"),
    (["study", "byzantine", "--seeds", "1", "--dim", "10", "--json"], "--json"),
    (["study", "byzantine", "--seeds", "1", "--dim", "10", "--plot"], "--plot"),
])
def test_an_unwritable_output_path_is_refused_before_any_work(capsys, tmp_path, monkeypatch,
                                                                argv, option, make):
    import fedrl.studies as studies
    if make == "missing folder":
        path = tmp_path / "no" / "such" / "out.png"
    elif make == "folder is a file":
        (tmp_path / "afile").write_text("x")
        path = tmp_path / "afile" / "out.png"
    else:
        path = tmp_path
    monkeypatch.setattr(studies, "byzantine_study", lambda **kw: pytest.fail("ran"))
    code, out, err = run(capsys, *argv, str(path))
    assert code == 2 and option in err and out == "" and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == (["afile"] if make == "folder is a "
                                                           "file" else [])


def test_an_export_beyond_generation_capacity_is_diagnosed_as_a_supply_shortfall(capsys):
    code, out, _ = run(capsys, "opf", "case30", "--export", "22=1000", "--json")
    data = json.loads(out)
    assert code == 3 and data["family"] == "supply shortfall"
    assert "network constraints" not in data["error"]


def test_a_solver_banner_never_reaches_stdout_under_json():
    from gridopt.opf.compiled import _installed_solvers
    if "HIGHS" not in _installed_solvers():
        pytest.skip("HiGHS is not installed")
    proc = brfed("opf", "case30", "--solver", "HIGHS", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["solver"] == "HIGHS"      # stdout is the JSON object alone


def test_a_closed_pipe_ends_the_command_quietly():
    """``brfed pf case118 | head -1``: the reader leaves early; no traceback, exit 141."""
    proc = subprocess.Popen([sys.executable, "-m", "fedrl.cli", "pf", "case118"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 141 and err == b""


def test_ctrl_c_exits_130_with_one_line(capsys, monkeypatch):
    from fedrl.cli import grid

    def interrupted(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(grid, "cmd_pf", interrupted)
    code, out, err = run(capsys, "pf", "case30")
    assert code == 130 and err == "brfed pf: interrupted\n" and out == ""


def test_warnings_are_one_line_without_source_lines():
    script = ("import sys, warnings\n"
              "from fedrl.cli import grid, main\n"
              "def warn(args):\n"
              "    warnings.warn('the layout check failed\\nsecond line', RuntimeWarning)\n"
              "    return 0\n"
              "grid.cmd_pf = warn\n"
              "sys.exit(main(['pf', 'case30']))\n")
    proc = fresh_python(script)
    assert proc.stderr == "brfed pf: warning: the layout check failed\n"


def test_version(capsys):
    from importlib.metadata import version
    code, out, _ = run(capsys, "--version")
    assert code == 0 and out == f"brfed {version('brfedmappo')}\n"


def test_help_and_the_cli_import_no_numerical_library():
    """``brfed --help`` must stay fast: building the parser imports neither cvxpy, numba nor
    torch (nor the grid core), and a power flow does not load cvxpy."""
    script = ("import sys\n"
              "import fedrl.cli\n"
              "try:\n"
              "    fedrl.cli.main(['--help'])\n"
              "except SystemExit:\n"
              "    pass\n"
              "heavy = ('cvxpy', 'numba', 'torch', 'gridopt', 'detection', 'scipy')\n"
              "print(sorted(m for m in heavy if m in sys.modules))\n"
              "from gridopt import run_ac_pf\n"
              "print('cvxpy' in sys.modules, 'torch' in sys.modules)\n")
    proc = fresh_python(script)
    lines = proc.stdout.strip().splitlines()
    assert lines[-2:] == ["[]", "False False"], proc.stdout


def test_a_one_shot_power_flow_imports_no_numba():
    """``brfed pf`` solves once: loading numba and its cached kernels (0.6-0.9 s of CPU) would cost
    more than the compiled loop saves, so the process never imports it."""
    script = ("import sys, contextlib, io\n"
              "import fedrl.cli\n"
              "with contextlib.redirect_stdout(io.StringIO()):\n"
              "    code = fedrl.cli.main(['pf', 'case118', '--json', '--enforce-q-limits'])\n"
              "print(code, sorted(m for m in ('numba', 'llvmlite', 'cvxpy', 'torch')\n"
              "                   if m in sys.modules))\n")
    proc = fresh_python(script)
    assert proc.stdout.strip().splitlines()[-1] == "0 []", proc.stdout


def test_an_unconverged_power_flow_exits_3_with_status_and_error_in_its_json(capsys):
    code, out, _ = run(capsys, "pf", "case30", "--max-iter", "1", "--json")
    d = json.loads(out)
    assert code == 3 and d["status"] == "not_converged" and not d["converged"]
    assert "--max-iter 1" in d["error"]
    code, out, _ = run(capsys, "pf", "case30", "--json")
    assert code == 0 and json.loads(out)["status"] == "converged"
    assert "error" not in json.loads(out)
    code, _, err = run(capsys, "pf", "")
    assert code == 2 and "CASE is empty" in err
