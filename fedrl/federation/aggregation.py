"""Federated aggregation rules over a stack of flat client updates.

The public contract: :func:`make_aggregator(name, **params) <make_aggregator>` returns a
callable ``agg(updates, reports) -> (update, diagnostics)`` where ``updates`` is an ``(M, d)``
real array (one flattened encoder update per client) and ``reports`` one
:class:`ClientReport` per client (its claimed windowed reward ``R_i``, detection quality
``eta_q,i = F1 (1 - FPR)`` and sample count ``n_i``), or ``None`` for default reports.
``update`` has shape ``(d,)`` and the dtype of ``updates``; ``diagnostics`` is a dict with at
least ``weights`` (per client, summing to 1 over the clients that count; 0 for excluded or
invalid ones), ``valid`` and ``rejected`` (uploads refused before aggregation, with the
reason), ``rule``, and per rule what was trimmed or excluded.

**Input.** Every problem either raises :class:`AggregationError` (a ``ValueError``) with a
message naming it, or rejects one client's upload; no other exception escapes.

* ``updates``: a 2-D ``(M, d)`` array with ``M, d >= 1``, or a sequence of ``M`` 1-D rows.
  ``float16``, ``float32`` and ``float64`` updates give a result in the same dtype; ``bool``
  and integer updates are converted to ``float64`` (the result is ``float64``). Complex (the
  imaginary part would be lost), object, string and wider float dtypes are refused. A 1-D or
  3-D array, ``None``, a string, a scalar or a refused dtype of a 2-D array raises; in a
  sequence of rows a bad row is only rejected.
* ``reports``: ``None`` or a sequence of exactly ``M`` :class:`ClientReport` whose fields are
  real numbers (Python or NumPy ints and floats, not ``bool``). Anything else (a dict, a field
  that is ``None`` or a string, a list of the wrong length) raises.
* An upload is **rejected** (it appears in ``rejected`` with the reason, gets weight 0, and the
  round goes on with the others) if its row is ``None``, not real, not 1-D of the expected
  length (the most common length among the rows; a tie goes to the longer) or has a NaN/Inf
  entry, or if its report's claims are non-finite (``"non-finite report"``) or out of range
  (``"report out of range: ..."``): ``|reward| > MAX_ABS_REWARD = 1e150`` (far beyond any
  reward, and below the square root of the largest float64, 1.3e154, so that claims, their
  differences, sums and squares stay finite in any float64 computation of the weights),
  ``quality`` outside ``[0, 1]``, ``n_samples <= 0``. A round with fewer valid uploads than
  the rule needs raises.

**Numerics.** Every rule computes in float64 and is range-safe, so finite input always gives a
finite result (no overflow to ``inf``, no weights or tiny values flushed to 0): means and
weighted means scale each coordinate by a power of two near its own largest magnitude (exact,
so ordinary input gives the bits of the plain formula) and are clipped to their inputs' range;
medians average the two middle values without overflow; sample counts and rewards are divided
by a power of two near their largest value before they are summed; distances are taken after
scaling all updates by one common power of two. Returning a result in the input dtype raises
:class:`AggregationError` if it does not fit there (a guard: means and order statistics lie
between their inputs).

Rules:

``fedavg``           ``sum_i (n_i / n) u_i``.
``median``           coordinate-wise median.
``trimmed_mean``     ``eq:tm``: per coordinate drop the ``floor(beta M)`` smallest and largest
                     values and average the rest (``beta`` in ``[0, 0.5)``).
``krum``             Blanchard et al.: the update with the smallest sum of squared distances to
                     its ``M - f - 2`` nearest neighbours (the original paper's count; needs
                     ``M >= f + 3``). Their guarantee needs ``M >= 2f + 3`` (``guarantee_holds``
                     in diagnostics); with four clients and ``f = 1`` it runs without one.
                     Scores equal up to a relative ``1e-12`` (the nearest pair always ties when
                     ``M - f - 2 = 1``) go to the lexicographically smallest tied update, so the
                     choice does not depend on client order; tied candidates are compared at
                     their first differing coordinate, ``O(d)`` per tied pair. ``scores`` in
                     diagnostics are sums of squared distances (``inf`` only if a true value
                     exceeds the float64 range; the choice is made on scaled, finite ones).
``reward_weighted``  the two-stage rule of ``eq:rwcoef`` / ``eq:rwupdate`` (below); needs at
                     least 3 valid uploads (of two, neither can be told to be the attacker).

**The reward-weighted rule.** Stage one finds the benign set ``S_bng`` around a robust centre:
the coordinate-wise ``beta``-trimmed mean if ``k = floor(beta M) >= 1``, else the
coordinate-wise median (three valid uploads at ``beta = 0.25`` would otherwise trim nothing and
centre on the plain mean), so the rule is robust at every ``M`` it accepts. A client is out if
any of three tests flags it; the two count tests compare a client's count with what an
exchangeable honest client would get, coordinate by coordinate, so tied coordinates (inputs
that are always zero give exactly zero gradients) add nothing instead of diluting the count:

1. *Trim excess* (only if ``k >= 1``). Let ``c_j`` be the number of values strictly outside the
   kept range of coordinate ``j`` (``2k``, fewer with ties at the range's edges, 0 where all
   values are equal); an exchangeable client is outside in ``E = sum_j c_j / M`` coordinates on
   average, variance ``V = sum_j (c_j / M)(1 - c_j / M)``. A client outside in more than
   ``max(E, median client count) + margin`` coordinates is out. Without ties ``E`` and ``V``
   are the binomial ``d p`` and ``d p (1 - p)``, ``p = 2k / M``; the median client's count
   keeps one central attacker (trimmed less than its share, as ALIE is) from making the honest
   clients look over-trimmed.
2. *Sign agreement*. Let ``a_j`` be the fraction of clients whose value in coordinate ``j`` has
   the sign of the centre's (0 is a sign of its own): ``E = sum_j a_j``,
   ``V = sum_j a_j (1 - a_j)``. A client agreeing in fewer than
   ``min(E, median client count) - margin`` coordinates is out. This catches updates that point
   away from the consensus (sign flips, inner-product manipulation) even inside a wide honest
   spread, and ignores each client's scale.
3. *Distance*: farther from the centre than ``distance_factor`` (3) times the median client
   distance (if that median is 0, anyone not at the centre).

The margin is the larger of ``z^2 / 6 + sqrt(z^4 / 36 + z^2 V)``, ``z = z_trim`` (4),
Bernstein's bound for a sum of independent Bernoulli coordinates (about ``z sqrt(V)``, but
valid where the rates are skewed: with independent coordinates an honest client is flagged
with probability below ``exp(-z^2 / 2)``, 3e-4), and ``z`` robust standard deviations
(1.4826 MAD) of the clients' own counts: the parameters of a network move together, so real
updates' coordinates are far from independent, and on PPO encoder updates honest clients'
counts spread several times wider than the binomial law (without this term the rule flagged an
honest client in 10 of 12 training rounds). The distance test needs more than a handful of
varying coordinates (with fewer than about 10, honest distances alone differ by 3x).
If the tests flag more than ``t = max(1, k)`` clients, or at least half of them, the benign
set is unclear and the rule returns the robust centre (``fallback`` names it, ``trimmed_mean``
or ``median``; the flagged clients are listed under ``suspects``). Diagnostics also give
``centre``, ``trimmed_fraction``, ``trim_limit``, ``agreement``, ``agreement_limit`` (as
fractions of ``d``), ``distance``, ``distance_limit`` and ``excluded`` (client -> reasons).

Stage two averages the benign clients' *whole* updates with weights
``w_i ~ (R_i - min_j R_j + s) * q_i`` over the benign set — ``eq:rwcoef``'s ``R_i * eta_q,i``
made non-negative for any sign of reward by a shift that keeps relative differences
(``s = max(|median R|, max R - min R)``), ``q_i`` the claimed detection quality. Claims are
self-reported, so each is first capped at the ``(t+1)``-th largest benign claim (``t`` the
number of outliers the rule tolerates): up to ``t`` clients lying at the top get no more than
the best honest claim, low claims are never raised, and a client that stage one excluded gets
nothing whatever it claims. With equal reports and nobody excluded the rule is the plain mean;
a client whose quality tends to 0 gets a weight tending to 0. If every benign client reports
quality 0 the benign clients are averaged uniformly.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import pdist, squareform

MAX_ABS_REWARD = 1e150
"""Largest accepted ``|reward|`` claim; larger claims are rejected like a NaN upload."""

_FLOATS = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))
# no scaling needed if the largest magnitude is within 2^(+-900) (sums of M values cannot
# overflow, nor small columns underflow) or, for squared distances, 2^(+-400)
_SAFE_EXPONENT, _SAFE_SQUARED_EXPONENT = 900, 400


class AggregationError(ValueError):
    """A round cannot be aggregated (too few valid uploads for the rule, bad input or
    parameters)."""


@dataclass(frozen=True)
class ClientReport:
    """What a client sends beside its update: claimed reward, detection quality, samples."""

    reward: float = 0.0
    quality: float = 1.0
    n_samples: int = 1


Aggregator = Callable[[np.ndarray, Sequence[ClientReport]], tuple[np.ndarray, dict]]


# ---------------------------------------------------------------------------- input checks
def _dtype_problem(dtype: np.dtype) -> str | None:
    """Why updates of this dtype cannot be aggregated (None if they can)."""
    if dtype.kind in "biu" or dtype in _FLOATS:
        return None
    if dtype.kind == "c":
        return f"complex dtype {dtype} (the imaginary part would be lost)"
    if dtype.kind == "f":
        return f"dtype {dtype} is not supported (float16, float32 or float64)"
    if dtype.kind == "O":
        return "object dtype (expected real numbers)"
    return f"non-numeric dtype {dtype}"


def _work_dtype(dtype: np.dtype) -> np.dtype:
    """The dtype of the result: floats keep theirs, bool and integers become float64."""
    return dtype if dtype in _FLOATS else np.dtype(np.float64)


def _rows(updates: object) -> tuple[list, int | None, dict[int, str]]:
    """The client rows, the expected length ``d``, and the rows that are not real 1-D arrays
    (with the reason; only for a sequence of rows: a bad 2-D array raises)."""
    if updates is None:
        raise AggregationError("updates is None; expected an (M, d) array of client updates")
    if isinstance(updates, np.ndarray):
        if updates.ndim != 2:
            raise AggregationError(
                f"updates must be a 2-D (M, d) array with one row per client, got a "
                f"{updates.ndim}-D array of shape {updates.shape}")
        problem = _dtype_problem(updates.dtype)
        if problem:
            raise AggregationError(f"updates have {problem}")
        return list(updates), updates.shape[1], {}
    if isinstance(updates, (str, bytes, dict)) or not isinstance(updates, Sequence):
        raise AggregationError(f"updates must be an (M, d) array or a sequence of 1-D rows, got "
                               f"{type(updates).__name__}")
    rows, bad = [], {}
    for i, u in enumerate(updates):
        try:
            row = None if u is None else np.asarray(u)
        except (ValueError, TypeError):             # e.g. a ragged nested list
            row = None
        rows.append(row)
        if row is None:
            bad[i] = "no update (None)" if u is None else "not an array of numbers"
        elif _dtype_problem(row.dtype):
            bad[i] = _dtype_problem(row.dtype)
    lengths = [r.shape[0] for i, r in enumerate(rows) if i not in bad and r.ndim == 1]
    d = max(set(lengths), key=lambda n: (lengths.count(n), n)) if lengths else None
    return rows, d, bad


def _check_reports(reports: object, m: int) -> list[ClientReport]:
    """The reports as a list, with their types checked (their values are checked per client)."""
    if reports is None:
        return [ClientReport() for _ in range(m)]
    if isinstance(reports, (str, bytes, dict, ClientReport)) or not isinstance(reports,
                                                                               Sequence):
        raise AggregationError(f"reports must be a sequence of ClientReport (one per client) or "
                               f"None, got {type(reports).__name__}")
    reports = list(reports)
    if len(reports) != m:
        raise AggregationError(f"{m} updates but {len(reports)} reports")
    for i, rep in enumerate(reports):
        if not isinstance(rep, ClientReport):
            raise AggregationError(f"report {i} is a {type(rep).__name__}, expected a "
                                   f"ClientReport")
        for name in ("reward", "quality", "n_samples"):
            v = getattr(rep, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise AggregationError(f"report {i}: {name} must be a real number, got "
                                       f"{type(v).__name__} {v!r}")
    return reports


def _report_problem(rep: ClientReport) -> str | None:
    """Why a client's claims are refused (None if they are usable)."""
    try:
        r, q, n = float(rep.reward), float(rep.quality), float(rep.n_samples)
    except OverflowError:                           # an int beyond the float64 range
        return "report out of range: a value beyond the float64 range"
    if not (math.isfinite(r) and math.isfinite(q) and math.isfinite(n)):
        return "non-finite report"
    if abs(r) > MAX_ABS_REWARD:
        return f"report out of range: |reward| = {abs(r):.3g} > {MAX_ABS_REWARD:.0e}"
    if not 0.0 <= q <= 1.0:
        return f"report out of range: quality {q:.3g} outside [0, 1]"
    if n <= 0:
        return f"report out of range: n_samples {n:.3g} must be > 0"
    return None


def _validate(updates: object, reports: object, minimum: int
              ) -> tuple[np.ndarray, np.dtype, list[ClientReport], np.ndarray, dict]:
    """Keep the usable uploads; count and name the rejected ones.

    Returns the valid rows as float64, the result dtype, their reports, their client indices
    and the diagnostics so far.
    """
    rows, d, bad = _rows(updates)
    m = len(rows)
    reports = _check_reports(reports, m)
    if m == 0:
        raise AggregationError("no updates (M = 0)")
    if d == 0:
        raise AggregationError("the updates are empty (dimension 0)")
    whole = isinstance(updates, np.ndarray)
    finite = np.isfinite(updates).all(axis=1) if whole else None
    rejected = {}
    keep = []
    for i, (u, rep) in enumerate(zip(rows, reports)):
        if whole:
            problem = None if finite[i] else f"{int(np.sum(~np.isfinite(u)))} non-finite entries"
        elif i in bad:
            problem = bad[i]
        elif u.ndim != 1 or u.shape[0] != d:
            problem = f"shape {u.shape}, expected " + (f"({d},)" if d else "a 1-D row")
        elif not np.all(np.isfinite(u)):
            problem = f"{int(np.sum(~np.isfinite(u)))} non-finite entries"
        else:
            problem = None
        problem = problem or _report_problem(rep)
        if problem:
            rejected[i] = problem
        else:
            keep.append(i)
    if len(keep) < minimum:
        raise AggregationError(f"{len(keep)} valid uploads of {m}; this rule needs at least "
                               f"{minimum} (rejected: {rejected})")
    if whole:
        dtype = _work_dtype(updates.dtype)
        U = updates if len(keep) == m else updates[keep]
    else:
        dtype = np.result_type(*[_work_dtype(rows[i].dtype) for i in keep])
        U = np.stack([rows[i] for i in keep])
    U = np.asarray(U, dtype=np.float64)
    diag = {"valid": keep, "rejected": rejected, "n_clients": m}
    return U, dtype, [reports[i] for i in keep], np.asarray(keep), diag


def _finish(out: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """The float64 result in the input dtype; an error if it does not fit there."""
    if not np.all(np.isfinite(out)):                # cannot happen for finite input: a guard
        raise AggregationError("the aggregate is not finite (an internal range error)")
    with np.errstate(over="ignore"):
        res = out.astype(dtype)
    if not np.all(np.isfinite(res)):
        raise AggregationError(
            f"the aggregate has entries up to {float(np.abs(out).max()):.3g}, beyond the "
            f"{dtype} range (max {float(np.finfo(dtype).max):.3g}); pass float64 updates")
    return res


def _check_beta(beta: object) -> float:
    if isinstance(beta, bool) or not isinstance(beta, numbers.Real) or not 0.0 <= beta < 0.5:
        raise AggregationError(f"beta must be a real number in [0, 0.5), got {beta!r}")
    return float(beta)


def _check_positive(name: str, x: object) -> float:
    if isinstance(x, bool) or not isinstance(x, numbers.Real) or not 0.0 < x < math.inf:
        raise AggregationError(f"{name} must be a finite real number > 0, got {x!r}")
    return float(x)


def _check_f(f: object) -> int:
    if isinstance(f, bool) or not isinstance(f, numbers.Integral) or f < 0:
        raise AggregationError(f"f must be an integer >= 0, got {f!r}")
    return int(f)


def _full_weights(m: int, valid: np.ndarray, w: np.ndarray) -> list[float]:
    out = np.zeros(m)
    out[valid] = w
    return out.tolist()


# ---------------------------------------------------------------------------- range-safe maths
def _exponent(amax: np.ndarray | float) -> np.ndarray:
    """``e`` with ``amax = f 2^e``, ``0.5 <= f < 1`` (0 for 0): ``ldexp(x, -e)`` has
    ``|x| < 1`` for ``|x| <= amax``, and the scaling is exact (barring underflow)."""
    return np.frexp(amax)[1]


def _scaled(X: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``ldexp(X, -e)``, skipped where nothing can overflow or underflow anyway (it is exact,
    so the result is the same; skipping it only saves a pass over the data)."""
    return X if np.all(np.abs(e) <= _SAFE_EXPONENT) else np.ldexp(X, -e)


def _unscaled(x: np.ndarray, e: np.ndarray) -> np.ndarray:
    return x if np.all(np.abs(e) <= _SAFE_EXPONENT) else np.ldexp(x, e)


def _distance_exponent(U: np.ndarray) -> int:
    """One power-of-two exponent ``g`` for all updates: squared distances of ``U 2^-g`` stay
    finite and their order exact (``g = 0`` where no scaling is needed)."""
    g = int(_exponent(np.abs(U).max()))
    return g if abs(g) > _SAFE_SQUARED_EXPONENT else 0


def _column_mean(X: np.ndarray) -> np.ndarray:
    """Column means of float64 ``X`` without overflow, exact-rounded like ``X.mean(axis=0)``."""
    e = _exponent(np.abs(X).max(axis=0))
    V = _scaled(X, e)
    r = np.clip(V.mean(axis=0), V.min(axis=0), V.max(axis=0))
    return _unscaled(r, e)


def _weighted_mean(w: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``w @ X`` for weights ``w >= 0`` summing to 1, without overflow."""
    rows = w > 0
    if not rows.all():
        w, X = w[rows], X[rows]
    e = _exponent(np.abs(X).max(axis=0))
    V = _scaled(X, e)
    r = np.clip(w @ V, V.min(axis=0), V.max(axis=0))
    return _unscaled(r, e)


def _median(X: np.ndarray) -> np.ndarray:
    """Coordinate-wise median; the two middle values are averaged without overflow."""
    m = X.shape[0]
    h = m // 2
    if m % 2:
        return np.partition(X, h, axis=0)[h]
    part = np.partition(X, [h - 1, h], axis=0)
    a, b = part[h - 1], part[h]
    with np.errstate(over="ignore", invalid="ignore"):
        s = a + b
    return np.where(np.isfinite(s), 0.5 * s, 0.5 * a + 0.5 * b)


def _normalised(x: np.ndarray) -> np.ndarray:
    """``x`` divided by a power of two near its largest magnitude (entries in ``(-1, 1)``)."""
    return np.ldexp(x, -_exponent(np.abs(x).max()))


# ---------------------------------------------------------------------------- rules
def fedavg(updates: np.ndarray, reports: Sequence[ClientReport] | None = None
           ) -> tuple[np.ndarray, dict]:
    """Sample-weighted mean (``n_samples`` must be finite and > 0, any size)."""
    U, dtype, reps, valid, diag = _validate(updates, reports, 1)
    n = _normalised(np.array([float(r.n_samples) for r in reps]))
    w = n / n.sum()
    diag["weights"] = _full_weights(diag["n_clients"], valid, w)
    return _finish(_weighted_mean(w, U), dtype), diag


def median(updates: np.ndarray, reports: Sequence[ClientReport] | None = None
           ) -> tuple[np.ndarray, dict]:
    """Coordinate-wise median."""
    U, dtype, reps, valid, diag = _validate(updates, reports, 1)
    diag["weights"] = _full_weights(diag["n_clients"], valid, np.full(len(reps), 1 / len(reps)))
    return _finish(_median(U), dtype), diag


def _trim_count(m: int, beta: float) -> int:
    return int(np.floor(_check_beta(beta) * m))


def _trimmed(U: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed mean and the (M, d) mask of entries strictly outside the kept range.

    Tied values at the range's edges count as kept, so the mask (unlike "which copy of a tied
    value was dropped") does not depend on the clients' order.
    """
    m = U.shape[0]
    srt = np.sort(U, axis=0)
    mean = _column_mean(srt[k:m - k])
    if not k:
        return mean, np.zeros(U.shape, bool)
    lo, hi = srt[k], srt[m - k - 1]
    return mean, (lo > U) | (hi < U)


def trimmed_mean(updates: np.ndarray, reports: Sequence[ClientReport] | None = None, *,
                 beta: float = 0.25) -> tuple[np.ndarray, dict]:
    """``eq:tm``: coordinate-wise ``beta``-trimmed mean."""
    _check_beta(beta)
    U, dtype, reps, valid, diag = _validate(updates, reports, 1)
    k = _trim_count(U.shape[0], beta)
    if U.shape[0] - 2 * k < 1:
        raise AggregationError(f"beta = {beta} trims every one of {U.shape[0]} clients")
    out, mask = _trimmed(U, k)
    diag["weights"] = _full_weights(diag["n_clients"], valid,
                                    np.full(len(reps), 1 / len(reps)))
    diag["trimmed_fraction"] = _full_weights(diag["n_clients"], valid, mask.mean(axis=1))
    diag["trimmed_per_coordinate"] = 2 * k
    return _finish(out, dtype), diag


def _lex_less(a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> bool:
    """Is ``a`` lexicographically smaller than ``b``? O(position of the first difference)."""
    for s in range(0, a.size, chunk):
        diff = np.flatnonzero(a[s:s + chunk] != b[s:s + chunk])
        if diff.size:
            j = s + int(diff[0])
            return bool(a[j] < b[j])
    return False


def krum(updates: np.ndarray, reports: Sequence[ClientReport] | None = None, *,
         f: int = 1) -> tuple[np.ndarray, dict]:
    """Krum: the update closest (squared L2) to its ``M - f - 2`` nearest neighbours."""
    f = _check_f(f)
    U, dtype, reps, valid, diag = _validate(updates, reports, f + 3)
    m = U.shape[0]
    nb = m - f - 2
    # a common power-of-two scale keeps squared distances finite and their order exact;
    # pairwise differences, not |a|^2 + |b|^2 - 2ab (which cancels catastrophically when the
    # updates share a large offset)
    g = _distance_exponent(U)
    dist = squareform(pdist(np.ldexp(U, -g) if g else U, "sqeuclidean"))
    np.fill_diagonal(dist, np.inf)
    scores = np.sort(dist, axis=1)[:, :nb].sum(axis=1)
    # ties (equal scores) go to the lexicographically smallest update, so that the choice
    # does not depend on the clients' order; only the tied candidates are compared
    tied = np.flatnonzero(scores <= scores.min() * (1 + 1e-12))
    best = int(tied[0])
    for c in tied[1:]:
        if _lex_less(U[c], U[best]):
            best = int(c)
    w = np.zeros(m)
    w[best] = 1.0
    with np.errstate(over="ignore"):
        raw_scores = np.ldexp(scores, 2 * g)        # inf only beyond the float64 range
    diag["weights"] = _full_weights(diag["n_clients"], valid, w)
    diag["scores"] = _full_weights(diag["n_clients"], valid, raw_scores)
    diag["selected"] = int(valid[best])
    diag["neighbours"] = nb
    diag["guarantee_holds"] = m >= 2 * f + 3      # Blanchard et al.'s condition
    return _finish(U[best], dtype), diag


def _count_test(hits: np.ndarray, z: float) -> tuple[np.ndarray, float, float]:
    """Per-client hit counts, their mean if the clients were exchangeable in every coordinate,
    and the margin beyond which a count is out: the larger of Bernstein's bound for a sum of
    independent Bernoulli coordinates (variance ``V``: ``P(count - mean > margin)``, and
    likewise below, under ``exp(-z^2 / 2)`` for ``margin = z^2 / 6 + sqrt(z^4 / 36 + z^2 V)``,
    skewed rates included) and ``z`` robust standard deviations (1.4826 MAD) of the clients'
    own counts. The second term is what real updates need: a network's parameters move
    together, so its coordinates are far from independent and honest clients' counts spread
    much wider than the binomial law says (measured on PPO encoder updates: trimmed fractions
    of 33-62 % against a binomial limit of 48 %)."""
    rate = hits.mean(axis=0)
    var = float(np.sum(rate * (1.0 - rate)))
    counts = hits.sum(axis=1)
    margin = z * z / 6 + math.sqrt(z ** 4 / 36 + z * z * var)
    spread = 1.4826 * float(np.median(np.abs(counts - np.median(counts))))
    return counts, float(rate.sum()), max(margin, z * spread)


def reward_weighted(updates: np.ndarray, reports: Sequence[ClientReport] | None = None, *,
                    beta: float = 0.25, distance_factor: float = 3.0,
                    z_trim: float = 4.0) -> tuple[np.ndarray, dict]:
    """The two-stage rule (see the module docstring)."""
    _check_beta(beta)
    distance_factor = _check_positive("distance_factor", distance_factor)
    z_trim = _check_positive("z_trim", z_trim)
    U, dtype, reps, valid, diag = _validate(updates, reports, 3)
    m, d = U.shape
    k = _trim_count(m, beta)
    if k:
        centre, mask = _trimmed(U, k)
        centre_rule = "trimmed_mean"
    else:                                   # no trimming: the plain mean would not be robust
        centre, mask = _median(U), np.zeros(U.shape, bool)
        centre_rule = "median"
    # 1. trim excess, against the tie-aware expectation or the median client's count (one
    # central attacker, trimmed less than its share, makes the honest clients look trimmed)
    n_out, e_out, margin = _count_test(mask, z_trim)
    trim_limit = max(e_out, float(np.median(n_out))) + margin
    over_trimmed = n_out > trim_limit
    # 2. sign agreement with the centre (the same, the other way round)
    n_agree, e_agree, margin = _count_test(np.sign(U) == np.sign(centre), z_trim)
    agree_limit = min(e_agree, float(np.median(n_agree))) - margin
    misaligned = n_agree < agree_limit
    # 3. distance, after a common power-of-two scaling (finite whatever the magnitudes)
    g = _distance_exponent(U)
    diff = np.ldexp(U, -g) - np.ldexp(centre, -g) if g else U - centre
    dist = np.linalg.norm(diff, axis=1)
    med = float(np.median(dist))
    far = dist > distance_factor * med      # a median of 0: anyone not at the centre is far
    out_mask = far | over_trimmed | misaligned
    with np.errstate(over="ignore"):
        raw_dist, raw_med = np.ldexp(dist, g), float(np.ldexp(med, g))
    diag.update({"centre": centre_rule,
                 "trimmed_fraction": _full_weights(diag["n_clients"], valid, n_out / d),
                 "trim_limit": trim_limit / d,
                 "agreement": _full_weights(diag["n_clients"], valid, n_agree / d),
                 "agreement_limit": agree_limit / d,
                 "distance": _full_weights(diag["n_clients"], valid, raw_dist),
                 "distance_limit": distance_factor * raw_med})
    reasons = {}
    for i in np.flatnonzero(out_mask):
        why = []
        if far[i]:
            why.append(f"distance {raw_dist[i]:.3g} > {distance_factor:g} x median {raw_med:.3g}")
        if over_trimmed[i]:
            why.append(f"trimmed in {n_out[i] / d:.0%} of coordinates > {trim_limit / d:.0%}")
        if misaligned[i]:
            why.append(f"sign agrees with the centre in {n_agree[i] / d:.0%} of coordinates "
                       f"< {agree_limit / d:.0%}")
        reasons[int(valid[i])] = "; ".join(why)
    t = max(1, k)
    if out_mask.sum() > min(t, (m - 1) // 2):
        diag.update({"fallback": centre_rule, "excluded": {}, "suspects": reasons,
                     "weights": _full_weights(diag["n_clients"], valid, np.full(m, 1 / m))})
        return _finish(centre, dtype), diag
    benign = np.flatnonzero(~out_mask)
    R = np.array([float(reps[i].reward) for i in benign])
    Q = np.array([float(reps[i].quality) for i in benign])
    Rc, Qc = _clip_claims(R, t), _clip_claims(Q, t)
    # a non-negative transform that keeps relative differences: shift so the lowest benign
    # reward sits at one "scale" above zero (scale: |median| or the spread, whichever larger).
    # Rewards are first divided by a power of two near the largest |reward| (the weights do not
    # change): every term is then at most 4, so nothing overflows.
    r = _normalised(Rc)
    scale = max(abs(float(np.median(r))), float(r.max() - r.min()))
    score = (r - r.min() + (scale if scale > 0 else 1.0)) * Qc
    if score.sum() <= 0:
        w_b = np.full(benign.size, 1.0 / benign.size)
    else:
        w_b = score / score.sum()
    w = np.zeros(m)
    w[benign] = w_b
    diag.update({"fallback": None, "excluded": reasons,
                 "weights": _full_weights(diag["n_clients"], valid, w),
                 "clipped_reward": {int(valid[i]): float(x) for i, x in zip(benign, Rc)},
                 "clipped_quality": {int(valid[i]): float(x) for i, x in zip(benign, Qc)}})
    return _finish(_weighted_mean(w_b, U[benign]), dtype), diag


def _clip_claims(x: np.ndarray, t: int) -> np.ndarray:
    """Cap every claim at the ``(t+1)``-th largest claim: up to ``t`` liars at the top are
    brought down to an honest client's value, so a lie buys at most what the best honest
    client claims. Low claims are never raised (they only cost the claimer)."""
    if x.size <= t:
        return x.copy()
    cap = np.sort(x)[x.size - 1 - t]
    return np.minimum(x, cap)


RULES = {"fedavg": fedavg, "median": median, "trimmed_mean": trimmed_mean, "krum": krum,
         "reward_weighted": reward_weighted}
PARAMS = {"fedavg": set(), "median": set(), "trimmed_mean": {"beta"}, "krum": {"f"},
          "reward_weighted": {"beta", "distance_factor", "z_trim"}}
_PARAM_CHECKS = {"beta": _check_beta, "f": _check_f,
                 "distance_factor": lambda x: _check_positive("distance_factor", x),
                 "z_trim": lambda x: _check_positive("z_trim", x)}


def make_aggregator(name: str, **params: float) -> Aggregator:
    """``agg(updates, reports) -> (update, diagnostics)`` for the named rule.

    Parameters: ``beta`` for ``trimmed_mean`` and ``reward_weighted`` (plus its
    ``distance_factor`` and ``z_trim``), ``f`` for ``krum``; they are checked here
    (:class:`AggregationError`), every input problem of a call raises
    :class:`AggregationError` or rejects that client's upload (see the module docstring).
    """
    if name not in RULES:
        raise ValueError(f"unknown aggregation rule {name!r}; known: {', '.join(RULES)}")
    unknown = set(params) - PARAMS[name]
    if unknown:
        raise ValueError(f"{name} takes {sorted(PARAMS[name]) or 'no'} parameters, "
                         f"got {sorted(unknown)}")
    for key, value in params.items():
        _PARAM_CHECKS[key](value)
    rule = RULES[name]

    def agg(updates: np.ndarray, reports: Sequence[ClientReport] | None = None
            ) -> tuple[np.ndarray, dict]:
        out, diag = rule(updates, reports, **params)
        diag["rule"] = name
        return out, diag

    agg.__name__ = f"{name}_aggregator"
    agg.rule = name
    agg.params = dict(params)
    return agg
