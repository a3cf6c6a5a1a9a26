"""The brfed command line: the JSON contract of pf and opf, help, exit codes, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fedrl.cli import main
from gridopt import load_case


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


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


def test_opf_islanded_socp(capsys):
    code, out, _ = run(capsys, "opf", "case30", "--formulation", "socp", "--islanded", "--json")
    data = json.loads(out)
    assert code == 0 and data["islanded"] and data["pg"][0] == pytest.approx(0, abs=1e-6)
    assert data["solver"] == "CLARABEL" and data["ac_check"]["slack_bus"] != 1


def test_opf_human_report(capsys):
    code, out, _ = run(capsys, "opf", "case118", "--dfacts", "7=0.2")
    assert code == 0 and "AC check" in out and "operating cost" in out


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
    assert {"events", "open_events"} <= set(d["islanding"])


def test_simulate_refuses_an_unwritable_plot_before_calibrating(capsys, tmp_path):
    code, _, err = run(capsys, "simulate", "--plot", str(tmp_path / "no" / "such" / "x.png"))
    assert code == 2 and "--plot" in err and "does not exist" in err
