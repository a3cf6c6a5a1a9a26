"""The learner, checked by hand: GAE, the clipped loss, the action mapping, the normaliser, the
encoder's flat vector; and train_gym's contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fedrl.agent.networks import (
    ActionMap,
    ActorCritic,
    BoxPolicy,
    deterministic_action,
    encoder_vector,
    from_env_action,
    load_encoder_vector,
    sample_action,
    to_env_action,
)
from fedrl.agent.normalizer import RunningMeanStd
from fedrl.agent.ppo import PPOConfig, RolloutBuffer, clipped_loss, compute_gae
from fedrl.ppo import train_gym


def test_gae_on_a_hand_computed_example():
    # two episodes: a truncated one of 3 steps (bootstraps from V = 4 of its last observation)
    # and a terminated one of 2 steps
    r = np.array([1.0, 0.0, 2.0, 1.0, -1.0])
    v = np.array([0.5, 1.0, 1.5, 0.2, 0.3])
    nv = np.array([1.0, 1.5, 4.0, 0.3, 9.9])          # 9.9 is ignored: step 4 terminates
    term = np.array([0, 0, 0, 0, 1], bool)
    ends = np.array([0, 0, 1, 0, 1], bool)
    g, lam = 0.9, 0.8
    d = [1 + g * 1.0 - 0.5, 0 + g * 1.5 - 1.0, 2 + g * 4.0 - 1.5, 1 + g * 0.3 - 0.2, -1 - 0.3]
    a4 = d[4]
    a3 = d[3] + g * lam * a4
    a2 = d[2]
    a1 = d[1] + g * lam * a2
    a0 = d[0] + g * lam * a1
    adv, ret = compute_gae(r, v, nv, term, ends, g, lam)
    assert adv == pytest.approx([a0, a1, a2, a3, a4])
    assert ret == pytest.approx(np.array([a0, a1, a2, a3, a4]) + v)


def test_the_buffer_links_next_values_and_bootstraps_at_truncation():
    buf = RolloutBuffer()
    for v in (0.1, 0.2, 0.3):
        buf.add(obs=np.zeros(2), action=np.zeros(1), logprob=0.0, reward=1.0, value=v)
    with pytest.raises(ValueError, match="end_episode"):
        buf.batch(PPOConfig())
    buf.end_episode(0.7)
    assert buf.data["next_values"] == [0.2, 0.3, 0.7]
    b = buf.batch(PPOConfig(gamma=1.0, gae_lambda=1.0))
    # undiscounted, lambda 1: the return is the reward-to-go plus the bootstrap
    assert b["returns"].numpy() == pytest.approx([3.7, 2.7, 1.7])


def test_the_clipped_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    model = ActorCritic(3, 2, hidden=(4,), embed=4, head_hidden=4)
    obs = torch.randn(5, 3)
    act = torch.randn(5, 2)
    with torch.no_grad():
        logp_now, ent, v_now = model.evaluate(obs, act)
    old_logp = logp_now - torch.tensor([0.5, -0.5, 0.0, 0.1, -0.1])    # ratios e^x
    adv = torch.tensor([1.0, -1.0, 2.0, 0.5, -0.5])
    ret = v_now + torch.tensor([1.0, 0.0, -1.0, 0.5, 0.3])
    old_v = v_now - torch.tensor([0.5, 0.0, 0.1, -0.3, 0.0])
    cfg = PPOConfig(clip=0.2, vf_coef=0.5, ent_coef=0.01)
    mb = {"obs": obs, "actions": act, "logprobs": old_logp, "advantages": adv,
          "returns": ret, "values": old_v}
    loss, st = clipped_loss(model, mb, cfg)
    ratio = np.exp([0.5, -0.5, 0.0, 0.1, -0.1])
    a = adv.numpy()
    a = (a - a.mean()) / (a.std(ddof=1) + 1e-8)
    pg = np.mean(np.maximum(-a * ratio, -a * np.clip(ratio, 0.8, 1.2)))
    vn, vo, rt = v_now.numpy(), old_v.numpy(), ret.numpy()
    vc = vo + np.clip(vn - vo, -0.2, 0.2)
    vl = 0.5 * np.mean(np.maximum((vn - rt) ** 2, (vc - rt) ** 2))
    want = pg + 0.5 * vl - 0.01 * ent.mean().item()
    assert loss.item() == pytest.approx(want, rel=1e-5)
    assert st["clipfrac"] == pytest.approx(np.mean(np.abs(ratio - 1) > 0.2))


def test_actions_map_onto_the_bounds_and_the_policy_starts_at_the_null_action():
    low, high = np.array([-0.2, 0.0]), np.array([0.2, 1.0])
    assert to_env_action(np.array([-5.0, 5.0]), low, high) == pytest.approx([-0.2, 1.0])
    assert to_env_action(np.array([0.0, -1.0]), low, high) == pytest.approx([0.0, 0.0])
    null = from_env_action(np.zeros(2), low, high)
    assert null == pytest.approx([0.0, -1.0])
    m = ActorCritic(4, 2, mean_init=null)
    with torch.no_grad():
        mu = m.actor(m.encoder(torch.randn(16, 4))).mean
    assert mu.numpy() == pytest.approx(np.tile(null, (16, 1)), abs=0.05)


def test_the_amplitude_map_moves_devices_by_the_chosen_amount_in_drawn_directions():
    # two D-FACTS devices (+-0.2), one BES (+-1), alpha_iso in [0, 1]
    low, high = np.array([-0.2, -0.2, -1.0, 0.0]), np.array([0.2, 0.2, 1.0, 1.0])
    amap = ActionMap(low, high, slice(0, 2))
    rng = np.random.default_rng(0)
    draws = np.array([amap.to_env(np.array([1.0, 0.0, 0.5, -1.0]), rng) for _ in range(4000)])
    assert np.abs(draws[:, 0]) == pytest.approx(0.2) and np.abs(draws[:, 1]) == pytest.approx(0.1)
    assert draws[:, 2] == pytest.approx(0.5) and draws[:, 3] == pytest.approx(0.0)
    # directions: fair coins, independent between devices
    up = draws[:, :2] > 0
    assert abs(up.mean() - 0.5) < 0.03 and abs((up[:, 0] == up[:, 1]).mean() - 0.5) < 0.03
    # the status quo: amplitude 0 (the bottom of the box), nothing else moving
    null = amap.status_quo()
    assert null == pytest.approx([-1.0, -1.0, 0.0, -1.0])
    assert amap.to_env(null, rng) == pytest.approx(np.zeros(4))
    with pytest.raises(ValueError, match="generator"):
        amap.to_env(null)
    with pytest.raises(ValueError, match="symmetric"):
        ActionMap(np.array([-0.1, 0.0]), high[:2], slice(0, 2))
    # shared: one amplitude for both devices, the policy's vector one entry shorter
    one = ActionMap(low, high, slice(0, 2), shared=True)
    assert one.size == 3 and one.mtd == slice(0, 1)
    x = one.to_env(np.array([0.0, 0.5, -1.0]), rng)
    assert np.abs(x[:2]) == pytest.approx([0.1, 0.1]) and x[2:] == pytest.approx([0.5, 0.0])
    assert one.status_quo() == pytest.approx([-1.0, 0.0, -1.0])
    with pytest.raises(ValueError, match="entries"):
        one.to_env(np.zeros(4), rng)
    # without an amplitude slice it is the plain affine map
    plain = ActionMap(low, high)
    assert plain.to_env(np.array([1.0, 0.0, 0.5, -1.0])) == pytest.approx([0.2, 0.0, 0.5, 0.0])


def test_the_normaliser_merges_batches_exactly():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 4))
    rms = RunningMeanStd((4,), epsilon=1e-12)
    for part in np.array_split(x, 7):
        rms.update(part)
    assert rms.mean == pytest.approx(x.mean(axis=0)) and rms.var == pytest.approx(x.var(axis=0))
    z = rms.normalize(x)
    assert np.abs(z.mean(axis=0)).max() < 1e-5 and z.dtype == np.float32
    other = RunningMeanStd((4,))
    other.load_state_dict(rms.state_dict())
    assert np.array_equal(other.normalize(x), z)


def test_the_encoder_vector_round_trips_and_is_the_same_size_for_every_head():
    a, b = ActorCritic(10, 3), ActorCritic(10, 7)
    va, vb = encoder_vector(a), encoder_vector(b)
    assert va.shape == vb.shape and va.dtype == np.float32
    load_encoder_vector(b, va)
    assert np.array_equal(encoder_vector(b), va)
    with pytest.raises(ValueError, match="entries"):
        load_encoder_vector(b, va[:-1])


def test_train_gym_returns_the_episode_returns():
    out = train_gym("Pendulum-v1", total_steps=1600, seed=0, n_envs=2, n_steps=400)
    assert len(out) == 8 and all(-2000 < r <= 0 for r in out)   # 2 x 800 steps of 200


def test_loading_an_encoder_vector_copies_it():
    m = ActorCritic(6, 2)
    v = encoder_vector(m) + 1.0
    keep = v.copy()
    load_encoder_vector(m, v)
    with torch.no_grad():
        for p in m.encoder.parameters():
            p.add_(1.0)                             # training moves the parameters ...
    assert np.array_equal(v, keep)                  # ... never the array they came from
    assert np.allclose(encoder_vector(m), keep + 1.0)


def test_the_beta_amplitude_head_log_prob_entropy_and_draws_are_the_beta_law():
    from scipy import stats
    torch.manual_seed(0)
    # action: [amplitude (Beta), BES, alpha_iso]; the amplitude starts at mode 0.9 with
    # log_std -1 (kappa0 = e^2 - 3)
    m = ActorCritic(4, 3, hidden=(8,), embed=8, head_hidden=8,
                    log_std_init=np.array([-1.0, -0.5, -0.5]),
                    mean_init=np.array([0.8, 0.0, -1.0]), beta=slice(0, 1))
    assert torch.exp(m.actor.log_conc).item() == pytest.approx(np.exp(2.0) - 3.0, rel=1e-5)
    obs = torch.randn(6, 4)
    with torch.no_grad():
        dist = m.actor(m.encoder(obs))
    assert isinstance(dist, BoxPolicy)
    # the deployed action: the Beta's mode (here about 0.9, i.e. 0.8 normalised), the mean
    # of the Gaussian entries
    det = deterministic_action(dist)
    assert det[:, 0].numpy() == pytest.approx(0.8, abs=0.02)
    assert det[:, 1:].numpy() == pytest.approx(dist.normal.mean[:, 1:].numpy())
    a = torch.tensor([[0.5, 0.3, -0.9]] * 6)
    lp = dist.log_prob(a)
    k = torch.exp(m.actor.log_conc)
    mode = torch.sigmoid(m.actor.net(m.encoder(obs))[:, 0]).detach()
    ref = torch.distributions.Beta(1 + mode * k, 1 + (1 - mode) * k)
    want0 = ref.log_prob(torch.tensor(0.75)) - np.log(2.0)     # u = 0.5 is x = 0.75
    assert lp[:, 0].detach().numpy() == pytest.approx(want0.detach().numpy(), rel=1e-5)
    want_rest = torch.distributions.Normal(dist.normal.mean, dist.normal.stddev).log_prob(a)
    assert lp[:, 1:].numpy() == pytest.approx(want_rest[:, 1:].numpy(), rel=1e-6)
    ent = dist.entropy()
    assert ent[:, 0].detach().numpy() == pytest.approx((ref.entropy() + np.log(2.0)).detach()
                                                       .numpy(), rel=1e-5)
    # draws: inside the box, the Beta law (one standard normal number per entry)
    g = torch.Generator().manual_seed(1)
    draws = np.stack([sample_action(dist, torch.randn(6, 3, generator=g)).numpy()
                      for _ in range(2000)])
    assert draws[..., 0].min() > -1.0 and draws[..., 0].max() < 1.0
    x = (draws[:, 0, 0] + 1.0) / 2.0
    ks = stats.kstest(x, stats.beta(float(ref.concentration1[0].detach()),
                                    float(ref.concentration0[0].detach())).cdf)
    assert ks.pvalue > 1e-3
    # a sample at the very bound keeps a finite log-probability
    assert torch.isfinite(dist.log_prob(torch.tensor([[1.0, 0.0, 0.0]] * 6))).all()
    # act() through the same code paths, gradients reach the concentration and the logit
    act, logp, _ = m.act(obs, torch.Generator().manual_seed(2))
    assert act.shape == (6, 3) and torch.isfinite(logp).all()
    lp2, e2, _ = m.evaluate(obs, act)
    (lp2.sum() + e2.sum()).backward()
    assert m.actor.log_conc.grad is not None and m.actor.log_conc.grad.abs().sum() > 0


def test_without_a_beta_slice_the_head_is_the_plain_gaussian():
    torch.manual_seed(0)
    m = ActorCritic(4, 2, hidden=(8,), embed=8, head_hidden=8)
    assert "actor.log_conc" not in m.state_dict()
    dist = m.actor(m.encoder(torch.randn(3, 4)))
    assert isinstance(dist, torch.distributions.Normal)
    noise = torch.randn(3, 2)
    assert torch.equal(sample_action(dist, noise), dist.mean + dist.stddev * noise)
    assert torch.equal(deterministic_action(dist), dist.mean)
