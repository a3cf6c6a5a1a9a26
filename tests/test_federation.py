"""Byzantine clients, differential privacy with Opacus' accountant, the Byzantine study and
their command lines."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fedrl.aggregation import ClientReport
from fedrl.byzantine import ATTACKS, ByzantineClient, ByzantineSchedule, alie_z, flip_rewards
from fedrl.cli import main
from fedrl.privacy import PrivacyAccountant, cumulative_epsilon, privatize, sigma_for_epsilon
from fedrl.studies import byzantine_study


@pytest.fixture
def honest():
    rng = np.random.default_rng(0)
    mu = rng.normal(size=200)
    return mu + 0.1 * rng.normal(size=(3, 200))


def test_each_attack_does_what_it_says(honest):
    rng = np.random.default_rng(1)
    u = honest[0]
    assert np.allclose(ATTACKS["scaled"](u, honest, rng, lam=-3.0), -3 * u)
    assert np.allclose(ATTACKS["sign_flip"](u, honest, rng), -u)
    g = ATTACKS["gaussian"](u, honest, rng)
    assert abs(np.std(g) / np.sqrt(np.mean(honest ** 2)) - 10) < 1.5
    assert np.allclose(ATTACKS["ipm"](u, honest, rng, epsilon=0.5), -0.5 * honest.mean(0))
    a = ATTACKS["alie"](u, honest, rng, f=1)
    assert np.allclose(a, honest.mean(0) - alie_z(4, 1) * honest.std(0))
    assert alie_z(4, 1) == 1.0 and alie_z(50, 24) > 1.7      # Baruch et al.'s z, floored at 1


def test_score_lying_claims_the_best_reward_and_perfect_quality(honest):
    sched = ByzantineSchedule.single(0, "score_lying")
    reports = [ClientReport(1.0, 0.3), ClientReport(5.0, 0.7), ClientReport(9.0, 0.6),
               ClientReport(7.0, 0.8)]
    U = np.vstack([honest[:1], honest])
    ups, reps, byz = sched.apply(U, reports, 0, np.random.default_rng(0))
    assert byz == [0] and reps[0].reward == 9.0 and reps[0].quality == 1.0
    assert np.allclose(ups[0], -U[0]) and np.allclose(ups[1:], U[1:])


def test_schedule_starts_at_its_round_and_label_flip_is_training_level():
    sched = ByzantineSchedule([ByzantineClient(2, "sign_flip", start_round=5)])
    U = np.ones((4, 3))
    reps = [ClientReport()] * 4
    same, _, byz = sched.apply(U, reps, 4, np.random.default_rng(0))
    assert byz == [] and np.array_equal(same, U)
    flipped, _, byz = sched.apply(U, reps, 5, np.random.default_rng(0))
    assert byz == [2] and np.array_equal(flipped[2], -U[2])
    lf = ByzantineClient(1, "label_flip")
    assert not lf.update_level and np.array_equal(lf.corrupt(U[1], U, None), U[1])
    assert np.array_equal(flip_rewards(np.array([1.0, -2.0])), [-1.0, 2.0])
    with pytest.raises(ValueError, match="unknown Byzantine attack"):
        ByzantineClient(0, "teleport")


def test_dp_clip_and_noise():
    rng = np.random.default_rng(2)
    u = np.full(10_000, 0.1)                         # norm 10
    out, note = privatize(u, c=1.0, sigma=0.0, rng=rng)
    assert np.linalg.norm(out) == pytest.approx(1.0) and note["clipped"]
    small = np.full(100, 0.001)
    out, note = privatize(small, c=1.0, sigma=0.0, rng=rng)
    assert np.array_equal(out, small) and not note["clipped"]
    noisy, _ = privatize(np.zeros(20_000), c=1.0, sigma=0.05, rng=rng)
    assert np.std(noisy) == pytest.approx(0.05, rel=0.03) and abs(noisy.mean()) < 0.002
    assert sigma_for_epsilon(1.0, 1e-5, 2.0) == pytest.approx(2 * math.sqrt(2 * math.log(1.25e5)))


def test_accountant_reproduces_a_published_value():
    """TF Privacy's documented example (N = 60000, batch 256, noise multiplier 1.12, 60 epochs,
    delta 1e-5) satisfies (2.92, 1e-5)-DP with the classical RDP conversion; Opacus' RDP values
    give exactly that, and its own tighter conversion a smaller epsilon."""
    from opacus.accountants.analysis.rdp import compute_rdp
    q, sigma = 256 / 60000, 1.12
    steps = math.ceil(60 * 60000 / 256)
    orders = [1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 3.0, 3.5, 4.0, 4.5] + list(range(5, 64)) + \
        [128, 256, 512]
    rdp = compute_rdp(q=q, noise_multiplier=sigma, steps=steps, orders=orders)
    eps = min(r - math.log(1e-5) / (a - 1) for r, a in zip(rdp, orders))
    assert round(eps, 2) == 2.92
    # through the public interface: the same mechanism; Opacus' conversion to (epsilon, delta)
    # (Balle et al. 2020) is tighter than the classical one, so below 2.92 but not far
    acc = PrivacyAccountant()
    acc.step(sigma, 1.0, rounds=steps, sample_rate=q)
    ours = acc.epsilon(1e-5)
    assert 0.75 * eps < ours < eps and acc.rounds == steps          # 2.52 against 2.92
    # the same number as Opacus' own RDPAccountant fed the same history
    from opacus.accountants import RDPAccountant
    ref = RDPAccountant()
    ref.history = [(sigma, q, steps)]
    assert ours == pytest.approx(ref.get_epsilon(1e-5), rel=1e-12)
    # half the noise spends far more
    loud = PrivacyAccountant()
    loud.step(sigma / 2, 1.0, rounds=steps, sample_rate=q)
    assert loud.epsilon(1e-5) > 3 * ours


def test_full_participation_rounds_compose():
    e10, _ = cumulative_epsilon(2.0, 1.0, 10, 1e-5)
    e100, _ = cumulative_epsilon(2.0, 1.0, 100, 1e-5)
    assert 0 < e10 < e100
    acc = PrivacyAccountant()
    for _ in range(10):
        acc.step(2.0, 1.0)
    assert acc.epsilon(1e-5) == pytest.approx(e10)
    # the exact Gaussian RDP at q = 1 (alpha / 2 z^2 per round) bounds what Opacus reports
    z = 2.0
    bound = min(100 * a / (2 * z * z) + math.log(1 / 1e-5) / (a - 1)
                for a in np.linspace(1.5, 200, 2000))
    assert e100 <= bound + 1e-9
    with pytest.raises(ValueError):
        acc.step(0.0, 1.0)


def test_byzantine_study_meets_the_targets():
    r = byzantine_study(dim=600, clients=4, byzantine=1, seeds=12, seed=5)
    red, err = r["reduction_vs_fedavg"], r["errors"]
    for attack in ("scaled", "gaussian", "sign_flip", "ipm"):
        assert red[attack]["reward_weighted"] >= 0.99, attack
    for attack in ("alie", "ipm", "score_lying"):
        assert err[attack]["reward_weighted"] <= 1.05 * err[attack]["trimmed_mean"], attack
    assert r["deviation_ratio"]["scaled"] > 5
    # what no rule fixes with four clients: ALIE sits inside the honest spread
    assert err["alie"]["fedavg"] < err["alie"]["trimmed_mean"]


def test_privacy_cli(capsys):
    assert main(["privacy", "--sigma", "2", "--clip", "1", "--rounds", "10", "--delta",
                 "1e-5", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["epsilon"] == pytest.approx(cumulative_epsilon(2.0, 1.0, 10, 1e-5)[0])
    assert d["noise_multiplier"] == 2.0
    assert main(["privacy", "--sigma", "0", "--clip", "1", "--rounds", "10"]) == 2


def test_study_cli_writes_json_and_a_chart(capsys, tmp_path):
    path = tmp_path / "bz.json"
    assert main(["study", "byzantine", "--dim", "200", "--seeds", "3", "--json", str(path)]) == 0
    d = json.loads(path.read_text())
    assert set(d["errors"]) == set(ATTACKS)
    png = tmp_path / "bz.png"
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert "reward_weighted" in capsys.readouterr().out
    assert main(["study", "byzantine", "--clients", "2", "--byzantine", "2"]) == 2
    same = tmp_path / "same.png"                 # the JSON would overwrite its own figure
    assert main(["study", "byzantine", "--dim", "20", "--seeds", "1", "--json", str(same)]) == 2
    assert not same.exists()


def test_privacy_edge_cases():
    with pytest.raises(ValueError, match="NaN or Inf"):
        privatize(np.array([np.nan, 1e3]), c=1.0, sigma=0.1, rng=np.random.default_rng(0))
    _, edge = cumulative_epsilon(100.0, 1.0, 1, 1e-5)   # lots of noise: no "too little" note
    assert not edge
    _, edge = cumulative_epsilon(0.01, 0.5, 100, 1e-5)  # the paper's sigma: a vacuous bound
    assert edge
    with pytest.warns(UserWarning, match="epsilon < 1"):
        sigma_for_epsilon(2.0, 1e-5, 1.0)


def test_large_noise_searches_larger_orders_and_never_reports_a_negative_epsilon(capsys):
    """At q = 1 the RDP of R rounds is R alpha / 2 z^2; Opacus converts with Balle et al.'s
    bound. With lots of noise the best order lies beyond RDP_ORDERS' largest (63): the wider
    search gives exactly the closed form's minimum over all orders tried, an interior optimum
    is left as it was, and huge noise reports 0, not the conversion's slightly negative value."""
    from fedrl.federation.privacy import RDP_ORDERS, RDP_ORDERS_HIGH

    def closed(z, rounds, delta, orders):
        a = np.asarray(orders, float)
        eps = rounds * a / (2 * z * z) - (np.log(delta) + np.log(a)) / (a - 1) \
            + np.log((a - 1) / a)
        return float(eps.min()), float(a[eps.argmin()])

    acc = PrivacyAccountant()
    acc.step(100.0, 1.0)
    want, order = closed(100.0, 1, 1e-5, RDP_ORDERS + RDP_ORDERS_HIGH)
    assert acc.epsilon(1e-5) == pytest.approx(want, rel=1e-9)
    assert acc.optimal_order == order > RDP_ORDERS[-1] and not acc.upper_edge_order
    assert want < closed(100.0, 1, 1e-5, RDP_ORDERS)[0]          # the narrow search was loose
    mid = PrivacyAccountant()
    mid.step(2.0, 1.0, rounds=10)                                  # interior optimum: unchanged
    assert mid.epsilon(1e-5) == pytest.approx(closed(2.0, 10, 1e-5, RDP_ORDERS)[0], rel=1e-9)
    huge = PrivacyAccountant()
    huge.step(1e6, 1.0)
    assert huge.epsilon(1e-5) == 0.0
    with pytest.raises(ValueError, match="overflows"):
        PrivacyAccountant().step(1e300, 1e-300)
    assert main(["privacy", "--sigma", "1e300", "--clip", "1e-300", "--rounds", "1"]) == 2
    assert "noise multiplier" in capsys.readouterr().err
