"""Fuzzing the grid core: mutated bundled cases through load, AC PF, DC PF and DC OPF.

Every mutant (seeded) is written as MATPOWER text and read back, then run through the whole
pipeline. Each stage must end in a typed error (a :class:`~gridopt.GridoptError`) or a
finite result; a non-converged AC power flow is a flagged result (``converged=False``, its
voltages finite, its mismatch a number or ``inf``), never NaN and never an untyped exception.
"""

from __future__ import annotations

import collections
import time
import warnings

import numpy as np
import pytest

from gridopt import (
    DCOPF,
    GridoptError,
    idx,
    load_case,
    read_matpower,
    run_ac_pf,
    run_dc_pf,
)
from gridopt.cases.matpower import matpower_text

# the audit's values: zeros of both signs, -1, the extremes of a double, infinities, NaN,
# numbers an int64 cannot hold, and a tiny one
VALUES = (0.0, -1.0, 1e308, -1e308, np.inf, -np.inf, np.nan, 1e20, float(2 ** 63), -0.0,
          1e-300)
MUTANTS_PER_CASE = 200
SEED = 20240601


def _mutate(case, rng: np.random.Generator) -> list[str]:
    """Apply 1-3 random mutations to ``case`` in place; returns what was done."""
    done = []
    for _ in range(int(rng.integers(1, 4))):
        op = rng.choice(["value", "value", "value", "value", "gencost", "base", "duplicate",
                         "swap", "delete", "second_ref", "isolate", "outage"])
        value = VALUES[int(rng.integers(len(VALUES)))]
        if op in ("value", "gencost"):
            name = "gencost" if op == "gencost" else str(rng.choice(["bus", "gen", "branch"]))
            arr = getattr(case, name)
            r, c = int(rng.integers(arr.shape[0])), int(rng.integers(arr.shape[1]))
            arr[r, c] = value
            done.append(f"{name}[{r}, {c}] = {value!r}")
        elif op == "base":
            case.base_mva = value
            done.append(f"baseMVA = {value!r}")
        elif op in ("duplicate", "swap"):
            i, j = rng.choice(case.n_bus, 2, replace=False)
            if op == "duplicate":
                case.bus[j, idx.BUS_I] = case.bus[i, idx.BUS_I]
            else:
                case.bus[[i, j], idx.BUS_I] = case.bus[[j, i], idx.BUS_I]
            done.append(f"{op} bus numbers of rows {i}, {j}")
        elif op == "delete":
            name = str(rng.choice(["bus", "gen", "branch", "gencost"]))
            arr = getattr(case, name)
            r = int(rng.integers(arr.shape[0]))
            setattr(case, name, np.delete(arr, r, axis=0))
            done.append(f"delete {name} row {r}")
        elif op == "second_ref":                  # another reference bus at a generator
            at_gen = np.flatnonzero(np.isin(case.bus[:, idx.BUS_I], case.gen[:, idx.GEN_BUS]))
            r = int(rng.choice(at_gen)) if at_gen.size else 0
            case.bus[r, idx.BUS_TYPE] = idx.REF
            done.append(f"bus row {r} a reference")
        elif op == "isolate":
            r = int(rng.integers(case.n_bus))
            case.bus[r, idx.BUS_TYPE] = idx.NONE
            done.append(f"bus row {r} isolated")
        else:                                     # a branch outage (may split an island off)
            r = int(rng.integers(case.n_branch))
            case.branch[r, idx.BR_STATUS] = 0
            done.append(f"branch row {r} out")
    return done


def _text_mutation(text: str, rng: np.random.Generator) -> tuple[str, str]:
    """Occasionally damage the text itself: a byte-order mark (must still load), a digit
    from another script (must not parse), a dropped line."""
    u = rng.random()
    if u < 0.05:
        return "\ufeff" + text, "BOM"
    if u < 0.08:
        lines = text.splitlines()
        k = int(rng.integers(len(lines)))
        if any(ch.isdigit() for ch in lines[k]):
            lines[k] = lines[k].replace("1", "\u0661", 1)      # ARABIC-INDIC DIGIT ONE
        return "\n".join(lines), f"arabic digit on line {k + 1}"
    if u < 0.11:
        lines = text.splitlines()
        k = int(rng.integers(len(lines)))
        return "\n".join(lines[:k] + lines[k + 1:]), f"line {k + 1} dropped"
    return text, ""


def _finite(*arrays) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a, float)))) for a in arrays)


def _stage(name: str, fn, check, outcome: collections.Counter, what: str):
    """Run one stage: a typed error or a result that passes ``check``; anything else fails."""
    try:
        res = fn()
    except GridoptError as exc:
        outcome[f"{name}: {type(exc).__name__}"] += 1
        return None
    except Exception as exc:                                  # pragma: no cover - the bug
        pytest.fail(f"{name} raised an untyped {type(exc).__name__} for {what}: {exc}")
    problem = check(res)
    assert problem is None, f"{name} for {what}: {problem}"
    flagged = not (res.converged if hasattr(res, "converged") else
                   getattr(getattr(res, "ac_check", None), "converged", True))
    outcome[f"{name}: result" + (" (flagged: not converged)" if flagged else "")] += 1
    return res


def _check_ac(res) -> str | None:
    if not _finite(res.vm, res.va_deg):
        return "non-finite voltages"
    if res.converged:
        if not (_finite(res.pg, res.qg, res.pf, res.qf, res.pt, res.qt, res.losses_mw)
                and res.mismatch <= 1e-8):
            return "converged with non-finite outputs"
    elif np.isnan(res.mismatch) or res.mismatch <= 1e-8:
        return f"not converged but the mismatch is {res.mismatch}"
    return None


def _check_dc(res) -> str | None:
    return None if _finite(res.va_deg, res.pf, res.pg) else "non-finite DC power flow"


def _check_opf(res) -> str | None:
    if res.status not in ("optimal", "optimal_inaccurate"):
        return f"status {res.status} without an error"
    if not (_finite(res.objective, res.pg, res.flow_mw, res.va_deg, res.shed_mw,
                    res.line_slack_mw) and np.isfinite(res.penalty)):
        return "non-finite OPF result"
    ac = res.ac_check
    if not _finite(ac.vm, ac.va_deg):
        return "non-finite AC check voltages"
    if ac.converged and not _finite(ac.losses_mw, ac.slack_pg_mw, ac.vm_min, ac.vm_max):
        return "converged AC check with non-finite outputs"
    return None


def test_mutated_bundled_cases_give_typed_errors_or_finite_results():
    rng = np.random.default_rng(SEED)
    bases = {name: load_case(name) for name in ("case30", "case118")}
    outcome: collections.Counter = collections.Counter()
    t0 = time.perf_counter()
    for name, base in bases.items():
        for _ in range(MUTANTS_PER_CASE):
            case = base.copy()
            done = _mutate(case, rng)
            text, damage = _text_mutation(matpower_text(case), rng)
            what = f"{name}: {'; '.join(done)}{'; ' + damage if damage else ''}"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")       # scipy's, numpy's: not the point here
                loaded = _stage("load", lambda t=text: read_matpower("fuzz.m", text=t),
                                lambda c: None, outcome, what)
                if loaded is None:
                    continue
                _stage("ac_pf", lambda c=loaded: run_ac_pf(c), _check_ac, outcome, what)
                _stage("dc_pf", lambda c=loaded: run_dc_pf(c), _check_dc, outcome, what)
                _stage("dc_opf", lambda c=loaded: DCOPF(c).solve(), _check_opf, outcome, what)
    elapsed = time.perf_counter() - t0
    total = 2 * MUTANTS_PER_CASE
    typed = sum(v for k, v in outcome.items() if ": result" not in k)
    flagged = sum(v for k, v in outcome.items() if "flagged" in k)
    results = sum(v for k, v in outcome.items() if ": result" in k)
    print(f"\n{total} mutants in {elapsed:.1f} s: {typed} typed errors, {results} finite "
          f"results ({flagged} of them flagged as not converged)")
    for key in sorted(outcome):
        print(f"  {outcome[key]:4d}  {key}")
    # the fuzz must reach every stage, both ways
    assert outcome["load: CaseDataError"] > 0.2 * total
    assert outcome["load: result"] > 0.2 * total
    for stage in ("ac_pf", "dc_pf", "dc_opf"):
        assert outcome[f"{stage}: result"] > 0.15 * total, stage
    assert outcome["ac_pf: result (flagged: not converged)"] > 0
    assert sum(v for k, v in outcome.items() if k.startswith("dc_opf") and
               ": result" not in k) > 5


@pytest.mark.parametrize("field, row, col, value", [
    ("gen", 3, idx.VG, 0.0), ("bus", 5, idx.VM, 0.0), ("bus", 9, idx.VM, 1e308),
    ("branch", 20, idx.BR_B, -1e308), ("bus", 12, idx.PD, 1e20), ("gen", 1, idx.PG, -1e308),
])
def test_extreme_but_finite_values_run_through_the_pipeline(field, row, col, value):
    """Values the reader must accept (MATPOWER does) but no solver can use: the power flows
    flag or refuse them, the OPF refuses them with the row and field."""
    case = load_case("case118")
    getattr(case, field)[row, col] = value
    case = read_matpower("x.m", text=matpower_text(case))
    outcome: collections.Counter = collections.Counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _stage("ac_pf", lambda: run_ac_pf(case), _check_ac, outcome, f"{field} {col} {value}")
        _stage("dc_pf", lambda: run_dc_pf(case), _check_dc, outcome, f"{field} {col} {value}")
        _stage("dc_opf", lambda: DCOPF(case).solve(), _check_opf, outcome,
               f"{field} {col} {value}")
    assert sum(outcome.values()) == 3
    if (field, col) == ("bus", idx.PD):          # 1e18 p.u. of load: no solver can use it
        assert outcome["dc_opf: CaseDataError"] == 1
