"""Aggregation rules: properties (hypothesis), the reward-weighted rule's guarantees, input
checks, range safety, and the public make_aggregator contract."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fedrl import aggregation
from fedrl.aggregation import MAX_ABS_REWARD, AggregationError, ClientReport, make_aggregator

RULES = [("fedavg", {}), ("median", {}), ("trimmed_mean", {"beta": 0.25}), ("krum", {"f": 1}),
         ("reward_weighted", {"beta": 0.25})]
ROBUST = [("median", {}), ("trimmed_mean", {"beta": 0.25}), ("krum", {}),
          ("reward_weighted", {"beta": 0.25})]

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=64)


def _reports(m, rng):
    return [ClientReport(float(rng.normal(10, 1)), float(rng.uniform(0.5, 0.9)), 10)
            for _ in range(m)]


@settings(max_examples=60, deadline=None)
@given(data=st.data(), m=st.integers(4, 9), d=st.integers(1, 12))
def test_permutation_invariance(data, m, d):
    U = data.draw(arrays(np.float64, (m, d), elements=finite))
    rng = np.random.default_rng(0)
    reps = _reports(m, rng)
    perm = data.draw(st.permutations(range(m)))
    for name, params in RULES:
        if name == "krum":
            params = {"f": 1}
        agg = make_aggregator(name, **params)
        a, _ = agg(U, reps)
        b, _ = agg(U[list(perm)], [reps[i] for i in perm])
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * (1 + np.abs(U).max()))


@settings(max_examples=60, deadline=None)
@given(m=st.integers(4, 9), row=arrays(np.float64, 7, elements=finite),
       dtype=st.sampled_from([np.float32, np.float64]))
def test_identical_updates_return_that_update_with_shape_and_dtype(m, row, dtype):
    U = np.tile(row, (m, 1)).astype(dtype)
    reps = _reports(m, np.random.default_rng(1))
    for name, params in RULES:
        out, diag = make_aggregator(name, **params)(U, reps)
        assert out.shape == (7,) and out.dtype == dtype
        np.testing.assert_allclose(out, U[0], rtol=1e-6, atol=1e-6 * (1 + np.abs(row).max()))
        assert diag["rule"] == name and len(diag["weights"]) == m


@settings(max_examples=40, deadline=None)
@given(m=st.integers(5, 12), scale=st.floats(1e2, 1e8), seed=st.integers(0, 10_000))
def test_robust_rules_are_bounded_whatever_the_byzantine_norm(m, scale, seed):
    """f < M/4 Byzantine clients: the output stays within a bound set by the honest updates,
    not by the size of the attack."""
    f = (m - 1) // 4
    assume(f >= 1)
    rng = np.random.default_rng(seed)
    d = 20
    honest = rng.normal(size=(m - f, d))
    byz = rng.normal(size=(f, d))
    byz = scale * byz / np.linalg.norm(byz, axis=1, keepdims=True)
    U = np.vstack([byz, honest])
    reps = _reports(m, rng)
    bound = 2 * np.abs(honest).max() * np.sqrt(d) + 1e-9
    for name, params in ROBUST:
        if name == "krum":
            params = {"f": f}
        out, _ = make_aggregator(name, **params)(U, reps)
        assert np.linalg.norm(out - honest.mean(axis=0)) <= bound, name


def test_fedavg_weights_by_samples():
    U = np.array([[0.0], [10.0]])
    out, diag = make_aggregator("fedavg")(U, [ClientReport(n_samples=1), ClientReport(n_samples=3)])
    assert out[0] == pytest.approx(7.5) and diag["weights"] == pytest.approx([0.25, 0.75])


def test_trimmed_mean_matches_the_definition():
    U = np.array([[1.0, 9.0], [2.0, 1.0], [3.0, 5.0], [100.0, 3.0], [4.0, 2.0]])
    out, diag = make_aggregator("trimmed_mean", beta=0.2)(U, None)
    assert out == pytest.approx([(2 + 3 + 4) / 3, (2 + 3 + 5) / 3])
    assert diag["trimmed_per_coordinate"] == 2


def test_krum_uses_m_minus_f_minus_2_neighbours():
    U = np.array([[0.0], [0.1], [0.2], [5.0], [50.0]])
    out, diag = make_aggregator("krum", f=1)(U, None)
    assert diag["neighbours"] == 2 and out[0] == pytest.approx(0.1)


def test_reward_weighted_is_the_plain_mean_with_equal_reports():
    rng = np.random.default_rng(3)
    U = rng.normal(size=(4, 50))
    reps = [ClientReport(5.0, 0.7, 10)] * 4
    out, diag = make_aggregator("reward_weighted", beta=0.25)(U, reps)
    assert diag["fallback"] is None and not diag["excluded"]
    np.testing.assert_allclose(out, U.mean(axis=0))


def test_reward_weighted_excludes_a_sign_flipper_and_weights_by_score():
    rng = np.random.default_rng(4)
    mu = rng.normal(size=500)
    U = mu + 0.3 * rng.normal(size=(4, 500))
    U[0] = -U[0]
    reps = [ClientReport(100.0, 0.7), ClientReport(100.0, 0.7), ClientReport(110.0, 0.7),
            ClientReport(90.0, 0.7)]
    out, diag = make_aggregator("reward_weighted", beta=0.25)(U, reps)
    assert list(diag["excluded"]) == [0] and diag["weights"][0] == 0.0
    w = np.array(diag["weights"])
    # the top claim (110) is capped at the next one (100): nobody outbids the runner-up
    assert w[2] == pytest.approx(w[1]) and w[1] > w[3] > 0 and w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(out, w[1:] @ U[1:])


def test_negative_rewards_map_to_positive_weights():
    rng = np.random.default_rng(5)
    U = rng.normal(size=(4, 100)) * 0.01 + 1.0
    reps = [ClientReport(r, 0.7) for r in (-50.0, -40.0, -45.0, -60.0)]
    _, diag = make_aggregator("reward_weighted", beta=0.25)(U, reps)
    w = np.array(diag["weights"])
    assert np.all(w > 0) and w[1] == pytest.approx(w[2]) and w[2] > w[0] > w[3]


def test_quality_to_zero_takes_the_weight_to_zero():
    rng = np.random.default_rng(6)
    U = rng.normal(size=(5, 100)) * 0.01 + 1.0
    for q in (0.1, 1e-3, 0.0):
        reps = [ClientReport(1.0, 0.7)] * 4 + [ClientReport(1.0, q)]
        # the robust clip keeps q from being lifted: four honest 0.7 leave a MAD of 0
        _, diag = make_aggregator("reward_weighted", beta=0.2)(U, reps)
        assert diag["weights"][4] <= q / (4 * 0.7 + q) + 1e-12


def test_a_lie_about_the_score_buys_no_more_than_the_best_honest_client():
    rng = np.random.default_rng(7)
    U = rng.normal(size=(5, 100)) * 0.01 + 1.0        # nobody is excluded
    honest = [ClientReport(r, q) for r, q in ((100, 0.70), (102, 0.72), (98, 0.69),
                                               (101, 0.71))]
    liar = ClientReport(1e6, 1.0)
    _, diag = make_aggregator("reward_weighted", beta=0.2)(U, honest + [liar])
    w = np.array(diag["weights"])
    assert diag["fallback"] is None and not diag["excluded"]
    assert w[4] <= w[:4].max() + 1e-12


def test_invalid_uploads_are_rejected_and_counted():
    rng = np.random.default_rng(8)
    U = rng.normal(size=(5, 10))
    U[1, 3] = np.nan
    out, diag = make_aggregator("trimmed_mean", beta=0.2)(U, None)
    assert diag["rejected"] == {1: "1 non-finite entries"} and diag["valid"] == [0, 2, 3, 4]
    assert diag["weights"][1] == 0.0 and np.all(np.isfinite(out))
    ragged = [np.zeros(10), np.zeros(9), np.ones(10), np.ones(10), np.ones(10)]
    _, diag = make_aggregator("median")(ragged, None)
    assert 1 in diag["rejected"] and "shape" in diag["rejected"][1]
    bad = [ClientReport(np.inf, 0.5)] + [ClientReport()] * 4
    _, diag = make_aggregator("fedavg")(rng.normal(size=(5, 3)), bad)
    assert diag["rejected"] == {0: "non-finite report"}


def test_too_few_valid_uploads_is_a_clear_error():
    U = np.full((4, 3), np.nan)
    U[0] = 1.0
    with pytest.raises(AggregationError, match="1 valid uploads of 4; this rule needs at least 4"):
        make_aggregator("krum", f=1)(U, None)
    with pytest.raises(AggregationError, match="updates but"):
        make_aggregator("fedavg")(np.zeros((3, 2)), [ClientReport()])


def test_make_aggregator_checks_names_and_parameters():
    with pytest.raises(ValueError, match="unknown aggregation rule"):
        make_aggregator("bulyan")
    with pytest.raises(ValueError, match="takes"):
        make_aggregator("median", beta=0.1)
    with pytest.raises(AggregationError, match="beta"):
        make_aggregator("trimmed_mean", beta=0.5)(np.zeros((4, 2)), None)


# ---------------------------------------------------------------------------- hostile input
def _honest_reports(m):
    return [ClientReport(100.0 + i, 0.7, 10) for i in range(m)]


@pytest.mark.parametrize("bad", [ClientReport(-1e308, 0.7), ClientReport(1e308, 0.7),
                                 ClientReport(-1.01 * MAX_ABS_REWARD, 0.7),
                                 ClientReport(1.0, 1.5), ClientReport(1.0, -0.1),
                                 ClientReport(1.0, 0.7, 10 ** 400)])
def test_an_out_of_range_claim_is_rejected_and_the_round_goes_on(bad):
    """A Byzantine reward of -1e308 used to make every weight NaN."""
    rng = np.random.default_rng(10)
    U = rng.normal(size=(5, 40)) * 0.1 + 1.0
    agg = make_aggregator("reward_weighted", beta=0.2)
    ref, _ = agg(U[1:], _honest_reports(4))
    out, diag = agg(U, [bad] + _honest_reports(4))
    assert list(diag["rejected"]) == [0] and "out of range" in diag["rejected"][0]
    assert diag["valid"] == [1, 2, 3, 4] and diag["weights"][0] == 0.0
    np.testing.assert_array_equal(out, ref)


def test_claims_at_the_bound_are_accepted_and_give_finite_weights():
    rng = np.random.default_rng(11)
    U = rng.normal(size=(5, 40)) * 0.1 + 1.0
    for r in (-MAX_ABS_REWARD, MAX_ABS_REWARD):
        out, diag = make_aggregator("reward_weighted", beta=0.2)(
            U, [ClientReport(r, 0.7)] + _honest_reports(4))
        w = np.array(diag["weights"])
        assert not diag["rejected"] and np.all(np.isfinite(out))
        assert np.all(w >= 0) and w.sum() == pytest.approx(1.0)


@settings(max_examples=60, deadline=None)
@given(rewards=st.lists(st.floats(-MAX_ABS_REWARD, MAX_ABS_REWARD), min_size=4, max_size=8),
       data=st.data())
def test_reward_weights_are_finite_for_any_claims_in_range(rewards, data):
    m = len(rewards)
    qualities = data.draw(st.lists(st.floats(0.0, 1.0), min_size=m, max_size=m))
    U = np.random.default_rng(12).normal(size=(m, 10)) * 0.01 + 1.0
    reps = [ClientReport(r, q) for r, q in zip(rewards, qualities)]
    out, diag = make_aggregator("reward_weighted", beta=0.25)(U, reps)
    w = np.array(diag["weights"])
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(w)) and np.all(w >= 0)
    assert w.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("n", [np.inf, np.nan, 0, -3])
def test_fedavg_rejects_a_bad_sample_count(n):
    """n_samples = inf used to give NaN."""
    U = np.array([[0.0], [10.0], [20.0]])
    out, diag = make_aggregator("fedavg")(U, [ClientReport(n_samples=n), ClientReport(n_samples=1),
                                              ClientReport(n_samples=3)])
    assert list(diag["rejected"]) == [0]
    assert diag["weights"] == pytest.approx([0.0, 0.25, 0.75]) and out[0] == pytest.approx(17.5)


def test_fedavg_weights_huge_sample_counts_correctly():
    """1e308 samples each used to give weights of 0 and a zero update."""
    U = np.array([[0.0], [12.0], [24.0]])
    out, diag = make_aggregator("fedavg")(U, [ClientReport(n_samples=1e308)] * 3)
    assert diag["weights"] == pytest.approx([1 / 3] * 3) and out[0] == pytest.approx(12.0)
    reps = [ClientReport(n_samples=n) for n in (1e308, 1e307, 1e307)]
    out, diag = make_aggregator("fedavg")(U, reps)
    assert diag["weights"] == pytest.approx([10 / 12, 1 / 12, 1 / 12])
    assert out[0] == pytest.approx(3.0)


def test_trimmed_mean_and_median_survive_the_edge_of_the_range():
    """1e308-sized updates used to give inf (trimmed mean), float32 near 3e38 a non-finite
    median."""
    U = np.full((5, 3), 1e308)
    U[0] = -1e308
    out, _ = make_aggregator("trimmed_mean", beta=0.2)(U, None)
    np.testing.assert_array_equal(out, [1e308] * 3)
    U32 = np.array([[3.0e38], [3.1e38], [3.2e38], [3.3e38]], np.float32)
    out, _ = make_aggregator("median")(U32, None)
    assert out.dtype == np.float32 and out[0] == pytest.approx(3.15e38, rel=1e-6)
    tiny = np.full((4, 2), 5e-324)                   # the smallest subnormal: not rounded to 0
    for name, params in RULES:
        out, _ = make_aggregator(name, **params)(tiny, None)
        np.testing.assert_array_equal(out, tiny[0])


def _check_finite_between_extremes(U):
    lo, hi = U.min(axis=0), U.max(axis=0)
    for name, params in RULES:
        with warnings.catch_warnings():
            warnings.simplefilter("error")               # no overflow on the way either
            out, _ = make_aggregator(name, **params)(U, None)
        assert out.dtype == U.dtype and np.all(np.isfinite(out)), name
        assert np.all(lo <= out) and np.all(out <= hi), name


@settings(max_examples=80, deadline=None)
@given(data=st.data(), m=st.integers(4, 7), d=st.integers(1, 6))
def test_finite_input_gives_a_finite_result_between_the_extremes(data, m, d):
    """Every rule is a (weighted) mean or an order statistic: whatever the magnitudes, the
    result is finite, in the input dtype, and between each coordinate's smallest and largest
    value."""
    U = data.draw(arrays(np.float64, (m, d), elements=st.floats(allow_nan=False,
                                                                allow_infinity=False)))
    _check_finite_between_extremes(U)
    U32 = data.draw(arrays(np.float32, (m, d), elements=st.floats(
        allow_nan=False, allow_infinity=False, width=32)))
    _check_finite_between_extremes(U32)


def test_a_result_beyond_the_input_dtype_is_an_error():
    with pytest.raises(AggregationError, match="beyond the float32 range"):
        aggregation._finish(np.array([1e39]), np.dtype(np.float32))
    assert aggregation._finish(np.array([1e38]), np.dtype(np.float32)).dtype == np.float32


def test_krum_tie_break_does_not_depend_on_client_order():
    """Three updates tie (nearest-neighbour distance 1) and differ only at one coordinate far
    into the vector: the lexicographically smallest wins, whatever the order."""
    d = 10_000
    U = np.tile(np.random.default_rng(13).normal(size=d), (4, 1))
    U[:, 9000] += [1.0, 0.0, 2.0, 10.0]
    for perm in itertools.permutations(range(4)):
        out, diag = make_aggregator("krum", f=1)(U[list(perm)], None)
        assert diag["selected"] == perm.index(1)
        np.testing.assert_array_equal(out, U[1])


@settings(max_examples=40, deadline=None)
@given(data=st.data(), d=st.integers(1, 8))
def test_krum_picks_the_lexicographically_smallest_of_the_nearest_pair(data, d):
    """With M = 4, f = 1 the two updates of the nearest pair always tie."""
    U = data.draw(arrays(np.float64, (4, d), elements=st.integers(-3, 3).map(float),
                         unique=False))
    perm = data.draw(st.permutations(range(4)))
    out, diag = make_aggregator("krum", f=1)(U, None)
    scores = np.array(diag["scores"])
    tied = np.flatnonzero(scores <= scores.min() * (1 + 1e-12))
    assert tuple(out) == min(tuple(U[i]) for i in tied)
    out_p, _ = make_aggregator("krum", f=1)(U[list(perm)], None)
    np.testing.assert_array_equal(out, out_p)


def test_krum_tie_break_does_not_sort_every_coordinate(monkeypatch):
    """The old tie-break lexsorted all d coordinates (1.4 s at d = 1e6); only tied candidates
    are compared now, at their first differing coordinate."""
    def no_lexsort(*args, **kwargs):
        raise AssertionError("np.lexsort over all coordinates")
    monkeypatch.setattr(np, "lexsort", no_lexsort)
    U = np.random.default_rng(14).normal(size=(4, 1000))
    out, diag = make_aggregator("krum", f=1)(U, None)
    assert np.array_equal(out, U[diag["selected"]])


_U = np.random.default_rng(15).normal(size=(4, 5))
_R = [ClientReport(1.0, 0.5, 1)] * 4
MALFORMED = {
    "None updates": (None, None, "updates is None"),
    "object dtype": (_U.astype(object), None, "object dtype"),
    "complex": (_U + 1j, None, "complex dtype.*imaginary part"),
    "strings": (_U.astype(str), None, "non-numeric dtype"),
    "1-D updates": (_U[0], None, "2-D .*got a 1-D array of shape \\(5,\\)"),
    "3-D updates": (_U[None], None, "2-D .*got a 3-D array"),
    "a string": ("abcd", None, "sequence of 1-D rows, got str"),
    "a scalar": (3.0, None, "sequence of 1-D rows, got float"),
    "no clients": (np.zeros((0, 5)), [], "no updates"),
    "no coordinates": (np.zeros((4, 0)), None, "dimension 0"),
    "reward None": (_U, [ClientReport(None, 0.5, 1)] + _R[1:], "report 0: reward must be a real"),
    "quality string": (_U, _R[:2] + [ClientReport(1.0, "0.5", 1)] + _R[3:],
                       "report 2: quality must be a real number, got str"),
    "bool n_samples": (_U, [ClientReport(1.0, 0.5, True)] + _R[1:], "n_samples must be a real"),
    "dict reports": (_U, [{"reward": 1.0, "quality": 0.5, "n_samples": 1}] * 4,
                     "report 0 is a dict, expected a ClientReport"),
    "one report": (_U, ClientReport(), "reports must be a sequence"),
    "too few reports": (_U, _R[:3], "4 updates but 3 reports"),
    "too many reports": (_U, _R * 2, "4 updates but 8 reports"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
@pytest.mark.parametrize(("name", "params"), RULES)
def test_malformed_input_is_a_named_aggregation_error(case, name, params):
    updates, reports, match = MALFORMED[case]
    with pytest.raises(AggregationError, match=match):
        make_aggregator(name, **params)(updates, reports)


@pytest.mark.skipif(np.dtype(np.longdouble).itemsize <= 8, reason="longdouble is float64 here")
def test_wider_floats_are_refused():
    with pytest.raises(AggregationError, match="not supported"):
        make_aggregator("median")(_U.astype(np.longdouble), None)


def test_bad_rows_in_a_list_are_rejected_with_the_reason():
    good = list(np.random.default_rng(16).normal(size=(4, 5)))
    rows = good + [None, good[0] + 1j, np.array([1.0, None, 2, 3, 4], dtype=object), "abcde",
                   [[1.0, 2.0], [3.0]], np.zeros((1, 5))]
    out, diag = make_aggregator("median")(rows, None)
    rej = diag["rejected"]
    assert diag["valid"] == [0, 1, 2, 3] and np.all(np.isfinite(out))
    assert rej[4] == "no update (None)" and "complex" in rej[5] and "object" in rej[6]
    assert "non-numeric" in rej[7] and rej[8] == "not an array of numbers" and "shape" in rej[9]
    with pytest.raises(AggregationError, match="0 valid uploads of 2.*complex"):
        make_aggregator("median")([np.ones(3) + 1j, np.ones(3) * 1j], None)


def test_bool_and_integer_updates_are_aggregated_as_float64():
    ints = np.arange(12).reshape(4, 3)
    for U in (ints, ints.astype(np.uint8), ints % 2 == 0):
        for name, params in RULES:
            out, _ = make_aggregator(name, **params)(U, None)
            ref, _ = make_aggregator(name, **params)(U.astype(np.float64), None)
            assert out.dtype == np.float64
            np.testing.assert_array_equal(out, ref)


@pytest.mark.parametrize(("name", "params", "match"), [
    ("trimmed_mean", {"beta": "0.25"}, "beta"), ("reward_weighted", {"beta": float("nan")}, "beta"),
    ("krum", {"f": 1.5}, "f must be an integer"), ("krum", {"f": True}, "f must be an integer"),
    ("reward_weighted", {"z_trim": 0}, "z_trim"),
    ("reward_weighted", {"distance_factor": float("inf")}, "distance_factor")])
def test_bad_parameters_are_named(name, params, match):
    with pytest.raises(AggregationError, match=match):
        make_aggregator(name, **params)


# ---------------------------------------------------------------------------- blind spots
def _round(rng, d, spread, tied=0.0, m=4):
    """Honest updates around a common mean (norm ~1, noise norm ~spread); the first
    ``tied`` fraction of the coordinates is exactly 0 for everyone."""
    mu = rng.normal(size=d) / np.sqrt(d)
    H = mu + rng.normal(scale=spread / np.sqrt(d), size=(m, d))
    H[:, :int(tied * d)] = 0.0
    return H


def test_reward_weighted_is_robust_when_floor_beta_m_is_zero():
    """Four uploads, one NaN: three valid at beta = 0.25 trim nothing. The centre used to be
    the plain mean and a x(-10) attacker stayed in (error 3.67 against the median's 0.20)."""
    rng = np.random.default_rng(17)
    d = 600
    err = {"reward_weighted": [], "median": [], "fedavg": []}
    for _ in range(5):
        H = _round(rng, d, 0.3, m=3)
        U = np.vstack([-10 * H[0], H[1:], np.full(d, np.nan)])
        reps = _honest_reports(4)
        target = H[1:].mean(axis=0)
        for name in err:
            params = {"beta": 0.25} if name == "reward_weighted" else {}
            out, diag = make_aggregator(name, **params)(U, reps)
            err[name].append(np.linalg.norm(out - target))
            assert list(diag["rejected"]) == [3]
            if name == "reward_weighted":
                assert diag["centre"] == "median" and list(diag["excluded"]) == [0]
    assert np.mean(err["reward_weighted"]) <= np.mean(err["median"])
    assert np.mean(err["reward_weighted"]) < 0.01 * np.mean(err["fedavg"])


def test_identical_honest_updates_do_not_hide_a_scaled_attacker():
    """Two honest clients with the same update put the median distance at 0, and a x10
    attacker used to stay in (nobody was "farther than 3 x 0")."""
    h = np.random.default_rng(20).normal(size=100)
    out, diag = make_aggregator("reward_weighted", beta=0.25)(np.vstack([10 * h, h, h]), None)
    assert list(diag["excluded"]) == [0]
    np.testing.assert_allclose(out, h)


def test_reward_weighted_needs_three_valid_uploads():
    U = np.vstack([np.ones((2, 3)), np.full((2, 3), np.nan)])
    with pytest.raises(AggregationError, match="2 valid uploads of 4; this rule needs at least 3"):
        make_aggregator("reward_weighted")(U, None)


@pytest.mark.parametrize(("attack", "spread", "tied"), [("sign_flip", 1.0, 0.6),
                                                        ("ipm", 2.0, 0.0), ("ipm", 2.0, 0.6)])
def test_reward_weighted_finds_attackers_hidden_by_ties_and_noise(attack, spread, tied):
    """60 % tied (always-zero) coordinates used to hide a sign flipper from the trim test
    (error 0.350 against FedAvg's 0.351); at honest spread 2 the IPM attacker sits inside the
    honest cloud and was never excluded."""
    rng = np.random.default_rng(18)
    err = {"reward_weighted": [], "fedavg": []}
    for _ in range(5):
        H = _round(rng, 1000, spread, tied)
        U = H.copy()
        U[0] = -H[0] if attack == "sign_flip" else -0.5 * H[1:].mean(axis=0)
        target = H[1:].mean(axis=0)
        out, diag = make_aggregator("reward_weighted", beta=0.25)(U, _honest_reports(4))
        assert list(diag["excluded"]) == [0] and diag["weights"][0] == 0.0
        err["reward_weighted"].append(np.linalg.norm(out - target))
        out, _ = make_aggregator("fedavg")(U, _honest_reports(4))
        err["fedavg"].append(np.linalg.norm(out - target))
    assert np.mean(err["reward_weighted"]) < 0.1 * np.mean(err["fedavg"])


@pytest.mark.parametrize("m", [3, 4, 7])
def test_reward_weighted_keeps_every_honest_client_under_ties_and_noise(m):
    """No false alarms, however noisy the honest updates or tied their coordinates (at least
    20 coordinates vary: with only a handful, honest distances alone differ by 3x)."""
    rng = np.random.default_rng(19)
    shapes = [(0.0, 50), (0.6, 50), (0.0, 2000), (0.6, 2000), (0.95, 2000)]
    for spread, (tied, d) in itertools.product((0.1, 1.0, 3.0), shapes):
        for _ in range(3):
            out, diag = make_aggregator("reward_weighted", beta=0.25)(
                _round(rng, d, spread, tied, m), _honest_reports(m))
            assert diag["fallback"] is None and not diag["excluded"], (spread, tied, d)
