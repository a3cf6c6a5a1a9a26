"""Case files: MATPOWER's numbers bundled exactly, the reader's coverage, typed errors."""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import pytest
from conftest import MATPOWER_DATA, matpower_case
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gridopt import CaseDataError, CaseFormatError, load_case, read_matpower, write_matpower
from gridopt.cases import BUNDLED


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_cases_hold_matpowers_exact_numbers(name):
    ours, theirs = load_case(name), matpower_case(name)
    assert ours.base_mva == theirs.base_mva
    for field in ("bus", "gen", "branch", "gencost"):
        a, b = getattr(ours, field), getattr(theirs, field)
        assert a.shape == b.shape and np.array_equal(a, b), field


def test_bundled_sizes_match_the_paper():
    c30, c118 = load_case("case30"), load_case("case118")
    assert (c30.n_bus, c30.n_branch, c30.n_gen) == (30, 41, 6)
    assert (c118.n_bus, c118.n_branch, c118.n_gen) == (118, 186, 54)
    # MATPOWER has rateA = 0 (unlimited) on no case118 line and TAP 0 where pypower differs
    assert np.all(c118.branch[:, 5] != 9900)


def test_every_matpower_file_loads_or_fails_with_a_typed_error():
    loaded = 0
    # the 7-23 MB synthetic grids take seconds each and add no format coverage
    for path in sorted(p for p in MATPOWER_DATA.glob("*.m") if p.stat().st_size < 3e6):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")      # mpc.dcline: see the test below
                case = read_matpower(path)
            loaded += 1
            assert case.n_bus > 0
        except CaseFormatError as exc:
            assert exc.line is not None or exc.field is not None, (path, exc)
    assert loaded >= 40


def test_unmodelled_dc_lines_are_announced():
    with pytest.warns(UserWarning, match="mpc.dcline is not modelled"):
        read_matpower(MATPOWER_DATA / "case_RTS_GMLC.m")


def test_write_read_round_trip_is_exact(tmp_path):
    case = matpower_case("case300")
    case.bus[:, 2] += np.random.default_rng(0).normal(size=case.n_bus) / 7.0
    write_matpower(case, tmp_path / "c.m", comment="round trip")
    back = read_matpower(tmp_path / "c.m")
    for field in ("bus", "gen", "branch", "gencost"):
        assert np.array_equal(getattr(case, field), getattr(back, field))
    assert back.bus_names == case.bus_names


PGLIB_STYLE = """%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%
%%%%  a PGLib-OPF style header, before the function line   %%%%
%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%%
function mpc = pglib_opf_case3_test
mpc.version = '2';
mpc.baseMVA = 100.0;

%% bus data
mpc.bus = [
	7	 3	 0.0	 0.0	 0.0	 0.0	 1	 1.00000	 0.00000	 230.0	 1	 1.10000	 0.90000;
	21	 2	 100.0	 20.0	 0.0	 0.0	 1	 1.00000	 0.00000	 230.0	 1	 1.10000	 0.90000;
	305	 1	 150.0	 30.0	 0.0	 5.0	 1	 1.00000	 0.00000	 230.0	 1	 1.10000	 0.90000;
];

%% generator data
mpc.gen = [
	7	 100.0	 0.0	 200.0	 -200.0	 1.0	 100.0	 1	 300.0	 0.0; % NG
	21	 100.0	 0.0	 200.0	 -200.0	 1.0	 100.0	 1	 300.0	 0.0; % NG
	305	 0.0	 0.0	 10.0	 -10.0	 1.0	 100.0	 0	 50.0	 0.0; % out of service
];

%% generator cost data
mpc.gencost = [
	2	 0.0	 0.0	 3	   0.011	  5.0	   0.000000	0	0	0; % NG
	1	 0.0	 0.0	 3	   0.0	  0.0	   100.0	 400.0	 300.0	 1500.0;
	2	 0.0	 0.0	 3	   0.000000	  0.000000	   0.000000	0	0	0;
];

%% branch data
mpc.branch = [
	7	 21	 0.01	 0.1	 0.02	 250	 250	 250	 0.0	 0.0	 1	 -30.0	 30.0;
	21	 305	 0.01	 0.1	 0.02	 250	 250	 250	 1.02	 3.0	 1	 -30.0	 30.0;
	7	 305	 0.01	 0.1	 0.02	 250	 250	 250	 0.0	 0.0	 1	 -30.0	 30.0;
	7	 305	 0.01	 0.1	 0.02	 250	 250	 250	 0.0	 0.0	 0	 -30.0	 30.0;
];
mpc.bus_name = {
	'first bus';
	'second';
	'third % not a comment';
};
% INFO    : trailing notes as PGLib writes them
"""


def test_pglib_style_file_with_comments_gaps_and_outages():
    case = read_matpower("pglib.m", text=PGLIB_STYLE)
    assert case.name == "pglib_opf_case3_test"
    assert list(case.bus_numbers) == [7, 21, 305]
    assert case.gen.shape == (3, 21) and case.gen[2, 7] == 0
    assert case.branch[3, 10] == 0 and case.branch[1, 8] == 1.02
    assert case.gencost.shape == (3, 10)
    assert case.bus_names[2] == "third % not a comment"
    assert case.line_of("gen", 1) == 18      # second generator row


@pytest.mark.parametrize("mutation, line, field, words", [
    (("mpc.bus = [", "mpc.bus = [\n\t1 2 3;"), 11, "mpc.bus", "rectangular"),
    (("\t21\t 2\t 100.0", "\t21\t 2\t 1O0.0"), 11, "mpc.bus", "not a number"),
    (("];\n\n%% generator data", "\n%% generator data"), 9, "mpc.bus", "never closed"),
    (("mpc.version = '2';", "mpc.version = '1';"), 5, "mpc.version", "version"),
    (("\t7\t 21\t 0.01", "\t8\t 21\t 0.01"), 31, "mpc.branch", "bus 8 is not in mpc.bus"),
    (("\t21\t 100.0\t 0.0", "\t22\t 100.0\t 0.0"), 18, "mpc.gen", "bus 22"),
    (("\t21\t 2\t 100.0", "\t7\t 2\t 100.0"), 11, "mpc.bus", "appears twice"),
    (("\t7\t 21\t 0.01\t 0.1", "\t7\t 21\t 0\t 0"), 31, "mpc.branch", "zero impedance"),
    (("\t21\t 2\t 100.0", "\t21\t 9\t 100.0"), 11, "mpc.bus", "not a bus type"),
    (("\t1\t 0.0\t 0.0\t 3\t   0.0\t  0.0\t   100.0\t 400.0\t 300.0\t 1500.0;",
      "\t1\t 0.0\t 0.0\t 3\t   0.0\t  0.0\t   0.0\t 400.0\t 300.0\t 1500.0;"), 25, "mpc.gencost",
     "must increase"),
    (("mpc.baseMVA = 100.0;", "mpc.baseMVA = -1;"), None, "mpc.baseMVA", "positive"),
    (("mpc.baseMVA = 100.0;", "x = 3;"), 6, None, "only 'mpc.<field> = value;'"),
])
def test_bad_files_name_line_and_field(mutation, line, field, words):
    old, new = mutation
    assert old in PGLIB_STYLE
    text = PGLIB_STYLE.replace(old, new, 1)
    with pytest.raises(CaseFormatError) as err:
        read_matpower("bad.m", text=text)
    exc = err.value
    assert words in str(exc)
    if line is not None:
        assert exc.line == line, str(exc)
    if field is not None:
        assert exc.field == field, str(exc)


def test_data_errors_are_case_data_errors():
    with pytest.raises(CaseDataError):
        read_matpower("x.m", text=PGLIB_STYLE.replace("\t7\t 21\t 0.01", "\t8\t 21\t 0.01"))


def test_unknown_case_name_and_missing_file():
    with pytest.raises(CaseFormatError, match="bundled cases"):
        load_case("case31")
    with pytest.raises(CaseFormatError, match="no such case file"):
        load_case("/nonexistent/x.m")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzzed_files_never_raise_anything_but_typed_errors(data):
    text = PGLIB_STYLE
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(text) - 1))
        op = data.draw(st.sampled_from(["delete", "insert", "replace", "drop_line"]))
        ch = data.draw(st.sampled_from(list("[];{}'%.,-e0123456789 \n\tabcInfNaN")))
        if op == "delete":
            text = text[:i] + text[i + 1:]
        elif op == "insert":
            text = text[:i] + ch + text[i:]
        elif op == "replace":
            text = text[:i] + ch + text[i + 1:]
        else:
            lines = text.splitlines()
            k = data.draw(st.integers(0, len(lines) - 1))
            text = "\n".join(lines[:k] + lines[k + 1:])
    with contextlib.suppress(CaseFormatError):
        read_matpower("fuzz.m", text=text)


# ------------------------------------------------------------------ field ranges (fuzz audit)
def _case30_text_with(matrix, row, col, value):
    from gridopt.cases.matpower import matpower_text
    case = load_case("case30")
    if matrix == "baseMVA":
        case.base_mva = value
    else:
        getattr(case, matrix)[row, col] = value
    return matpower_text(case)


@pytest.mark.parametrize("matrix, row, col, value, column", [
    ("gen", 2, 8, -np.inf, "PMAX"),              # an upper limit of -Inf is no "no limit"
    ("gen", 2, 9, np.inf, "PMIN"),
    ("branch", 4, 5, -1.0, "RATE_A"),
    ("gen", 1, 3, -100.0, "QMAX"),               # below QMIN
    ("bus", 6, 11, 0.8, "VMAX"),                 # below VMIN = 0.94
    ("branch", 10, 8, -1.0, "TAP"),
    ("bus", 3, 7, -1.0, "VM"),
    ("gen", 0, 7, 1e15, "GEN_STATUS"),
    ("branch", 7, 10, 2.0, "BR_STATUS"),
    ("bus", 0, 0, 1e20, "BUS_I"),
    ("bus", 0, 0, float(2 ** 63), "BUS_I"),
    ("bus", 0, 0, np.inf, "BUS_I"),
    ("gencost", 1, 3, np.inf, "NCOST"),
    ("gencost", 0, 6, -np.inf, "COST"),          # c0 = -Inf: an objective of -Inf
    ("branch", 3, 11, np.inf, "ANGMIN"),
    ("branch", 3, 12, -np.inf, "ANGMAX"),
    ("branch", 3, 11, 45.0, "ANGMIN"),           # above ANGMAX (set to 30 below)
    ("bus", 9, 2, np.inf, "PD"),
    ("bus", 9, 4, -np.inf, "GS"),
    ("branch", 2, 9, 400.0, "SHIFT"),
    ("gen", 3, 16, -1.0, "RAMP_AGC"),
])
def test_impossible_values_name_the_line_and_field(matrix, row, col, value, column):
    from gridopt.cases.matpower import matpower_text
    case = load_case("case30")
    getattr(case, matrix)[row, col] = value
    if (matrix, col, value) == ("branch", 11, 45.0):
        case.branch[row, 12] = 30.0              # ANGMIN 45 > ANGMAX 30 degrees
    with pytest.raises(CaseDataError) as err:
        read_matpower("bad.m", text=matpower_text(case))
    exc = err.value
    assert f"column {column}" in str(exc) and exc.field == f"mpc.{matrix}", str(exc)
    assert exc.line == read_matpower("ok.m", text=matpower_text(load_case("case30"))).line_of(
        matrix, row)


def test_base_mva_outside_its_range_is_refused():
    for value in (1e308, 1e-300, np.inf):
        with pytest.raises(CaseDataError, match="baseMVA"):
            read_matpower("b.m", text=_case30_text_with("baseMVA", 0, 0, value))


@pytest.mark.parametrize("matrix, col, value", [
    ("gen", 3, np.inf), ("gen", 4, -np.inf), ("gen", 8, np.inf), ("gen", 9, -np.inf),
    ("branch", 5, np.inf), ("branch", 6, np.inf), ("branch", 11, -np.inf),
    ("branch", 12, np.inf), ("bus", 11, np.inf), ("gen", 16, np.inf),
])
def test_infinity_loads_where_matpower_means_no_limit(matrix, col, value):
    from gridopt import run_ac_pf
    case = read_matpower("ok.m", text=_case30_text_with(matrix, 1, col, value))
    assert getattr(case, matrix)[1, col] == value
    assert run_ac_pf(case).converged


def test_bus_numbers_up_to_two_to_the_53_are_exact():
    from gridopt import Network
    from gridopt.cases.matpower import matpower_text
    case = load_case("case30")
    big = 2 ** 53 - 1
    old = case.bus[5, 0]
    case.bus[5, 0] = big
    for arr, col in ((case.gen, 0), (case.branch, 0), (case.branch, 1)):
        arr[arr[:, col] == old, col] = big
    back = read_matpower("big.m", text=matpower_text(case))
    assert back.bus_numbers[5] == big and back.bus_index(big)[0] == 5
    Network(back)
    with pytest.raises(CaseDataError, match="is not in the case"):
        back.bus_index(float(2 ** 63))


def test_a_utf8_byte_order_mark_is_skipped(tmp_path):
    from gridopt.cases.matpower import matpower_text
    text = matpower_text(load_case("case30"))
    path = tmp_path / "bom.m"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    assert read_matpower(path).n_bus == 30
    assert load_case(path).n_bus == 30
    assert read_matpower("bom.m", text="\ufeff" + text).n_bus == 30


@pytest.mark.parametrize("digit", ["\u0661", "\uff11", "\u0967"])   # Arabic-Indic, full-width,
def test_digits_of_other_scripts_are_not_numbers(digit):           # Devanagari one
    text = PGLIB_STYLE.replace("\t21\t 2\t 100.0", f"\t21\t 2\t {digit}00.0", 1)
    with pytest.raises(CaseFormatError, match="not a number") as err:
        read_matpower("digits.m", text=text)
    assert err.value.line == 11 and err.value.field == "mpc.bus"
    scalar = PGLIB_STYLE.replace("mpc.baseMVA = 100.0;", f"mpc.baseMVA = {digit}00.0;")
    with pytest.raises(CaseFormatError, match="not a number"):
        read_matpower("digits.m", text=scalar)


def test_arrays_changed_after_loading_are_checked_by_the_network():
    from gridopt import Network
    case = load_case("case30")
    case.gen[2, 8] = -np.inf
    with pytest.raises(CaseDataError, match="PMAX"):
        Network(case)
    case = load_case("case30")
    case.base_mva = 1e-4                    # valid, but 1e308 MW of load overflows per unit
    case.bus[4, 2] = 1e305
    with pytest.raises(CaseDataError, match="not finite in per unit"):
        Network(case)
