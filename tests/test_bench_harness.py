"""The benchmark harness's logic (no timed assertions: the clocks are fakes)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import harness  # noqa: E402
from harness import Contender, interleave, order_for, stats, verdict  # noqa: E402


class FakeClock:
    """A clock that each contender advances by its own fixed cost per call."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def costing(clock: FakeClock, seconds, answer=lambda x: x, log=None, name=""):
    seq = iter(seconds) if not callable(seconds) else None

    def run(x):
        if log is not None:
            log.append(name)
        clock.t += next(seq) if seq is not None else seconds(x)
        return answer(x)
    return run


def test_stats_median_and_quartiles_in_ms():
    s = stats([0.001, 0.002, 0.003, 0.004, 0.100])      # an outlier does not move the median
    assert s["median"] == pytest.approx(3.0)
    assert s["q25"] == pytest.approx(2.0)
    assert s["q75"] == pytest.approx(4.0)
    assert s["iqr"] == pytest.approx(2.0)
    assert s["n"] == 5


def test_order_abab_and_abba():
    assert order_for(0, ["a", "b", "c"]) == ["a", "b", "c"]
    assert order_for(1, ["a", "b", "c"]) == ["a", "b", "c"]
    assert order_for(1, ["a", "b"], "abba") == ["b", "a"]
    assert order_for(2, ["a", "b"], "abba") == ["a", "b"]
    with pytest.raises(ValueError):
        order_for(0, ["a"], "best")


def test_interleaved_calls_alternate_per_repetition():
    log: list[str] = []
    clock = FakeClock()
    cs = [Contender("ours", costing(clock, lambda x: 1e-3, log=log, name="ours")),
          Contender("peer", costing(clock, lambda x: 2e-3, log=log, name="peer"))]
    res = interleave(cs, lambda r: r, reps=3, warmup=1, compare=lambda a, b: abs(a - b),
                     tol=0, wall=clock, cpu=clock)
    assert log == ["ours", "peer"] * 4                 # 1 warm-up + 3 timed, A,B,A,B
    assert [r for r, _ in res["_call_order"]] == [-1, -1, 0, 0, 1, 1, 2, 2]
    assert res["contenders"]["ours"]["wall_ms"]["n"] == 3
    assert res["contenders"]["peer"]["cpu_ms"]["n"] == 3
    assert "_call_order" not in harness.clean(res)


def test_medians_and_ratio_from_same_repetitions():
    clock = FakeClock()
    ours_t = [0.010, 0.001, 0.001, 0.001, 0.001]       # warm-up first, then 1 ms x 4
    peer_t = [0.010, 0.004, 0.004, 0.100, 0.004]       # one slow outlier
    cs = [Contender("ours", costing(clock, ours_t)), Contender("peer", costing(clock, peer_t))]
    res = interleave(cs, lambda r: 1.0, reps=4, warmup=1, compare=lambda a, b: 0.0, tol=1e-9,
                     wall=clock, cpu=clock)
    assert res["contenders"]["ours"]["wall_ms"]["median"] == pytest.approx(1.0)
    assert res["contenders"]["peer"]["wall_ms"]["median"] == pytest.approx(4.0)   # not the mean
    p = res["peers"]["peer"]
    assert p["status"] == "ok"
    assert p["ratio_wall"] == pytest.approx(4.0)
    assert p["ratio_cpu"] == pytest.approx(4.0)
    assert p["ratio_wall_paired"] == pytest.approx(4.0)


def test_mismatch_gets_no_ratio_and_reports_max_difference():
    clock = FakeClock()
    cs = [Contender("ours", costing(clock, lambda x: 1e-3)),
          Contender("close", costing(clock, lambda x: 2e-3, answer=lambda x: x + 1e-9)),
          Contender("off", costing(clock, lambda x: 2e-3,
                                   answer=lambda x: x + (0.5 if x == 2 else 0.0)))]
    res = interleave(cs, lambda r: float(r), reps=4, warmup=0,
                     compare=lambda a, b: abs(a - b), tol=1e-6, wall=clock, cpu=clock)
    assert res["peers"]["close"]["status"] == "ok"
    assert "ratio_wall" in res["peers"]["close"]
    off = res["peers"]["off"]
    assert off["status"] == "mismatch"                 # one bad repetition is enough
    assert off["max_diff"] == pytest.approx(0.5)
    assert off["worst_repetition"] == 2 and off["repetitions_outside_tol"] == 1
    assert not any(k.startswith("ratio") for k in off)


def test_non_finite_difference_is_a_mismatch():
    v = verdict([0.0, float("nan")], tol=1.0)
    assert v["status"] == "mismatch" and v["max_diff"] == "inf"


def test_peer_that_raises_is_an_error_without_ratio_and_ours_keeps_going():
    clock = FakeClock()

    def broken(x):
        if x >= 1:
            raise RuntimeError("no")
        return x

    cs = [Contender("ours", costing(clock, lambda x: 1e-3)), Contender("bad", broken)]
    res = interleave(cs, lambda r: r, reps=3, warmup=0, compare=lambda a, b: 0.0,
                     wall=clock, cpu=clock)
    assert res["peers"]["bad"]["status"] == "error"
    assert "RuntimeError" in res["peers"]["bad"]["error"]
    assert "ratio_wall" not in res["peers"]["bad"]
    assert res["contenders"]["ours"]["wall_ms"]["n"] == 3


def test_prepare_is_untimed_and_per_call():
    clock = FakeClock()
    prepared = []

    def prep(x):
        clock.t += 1.0                                 # untimed: must not reach the medians
        prepared.append(x)
        return x

    cs = [Contender("ours", costing(clock, lambda x: 1e-3), prepare=prep),
          Contender("peer", costing(clock, lambda x: 1e-3), prepare=prep)]
    res = interleave(cs, lambda r: r, reps=2, warmup=1, compare=lambda a, b: 0.0,
                     wall=clock, cpu=clock)
    assert prepared == [-1, -1, 0, 0, 1, 1]
    assert res["contenders"]["ours"]["wall_ms"]["median"] == pytest.approx(1.0)


def test_same_input_for_every_contender_in_a_repetition():
    seen: dict[str, list] = {"ours": [], "peer": []}
    draws = iter(range(100))
    cs = [Contender(n, lambda x, n=n: seen[n].append(x)) for n in ("ours", "peer")]
    interleave(cs, lambda r: next(draws), reps=5, warmup=2)
    assert seen["ours"] == seen["peer"] == list(range(7))
