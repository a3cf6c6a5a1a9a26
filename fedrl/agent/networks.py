"""One microgrid's actor-critic: a shared encoder ``E_Phi`` and private heads.

The encoder maps the fixed-length observation of :mod:`fedrl.env.features` to an embedding;
it has the same architecture and size in every microgrid, and it is the only part that is
federated (:func:`encoder_vector` / :func:`load_encoder_vector` flatten it to the upload). The
actor head is a Gaussian ``N(mu(h), diag(sigma^2))`` with a state-independent log standard
deviation and the microgrid's own action size; the critic head maps the embedding to a value
(or, with a centralised critic, the embeddings of every microgrid's observation).

Actions live in a normalised box ``[-1, 1]^d``: :func:`to_env_action` clips a sample to the
box and maps it affinely onto the environment's physical bounds. The log-probability is that of
the unclipped sample (clipping outside the distribution, as CleanRL and SB3 do): the policy
gradient stays that of a plain Gaussian, its entropy has a closed form, and an action at a
bound (D-FACTS at +-20 %, ``alpha_iso`` at 1) is reachable with a finite mean, which a tanh
squash would only approach. :class:`ActionMap` adds the one exception: D-FACTS set-points are
chosen as an amplitude whose direction the actuator draws (see there why).

Initialisation follows the well-tested PPO details: orthogonal weights, gain ``sqrt(2)`` in
hidden layers, 0.01 for the policy mean and 1 for the value output, zero biases.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.special import betaincinv, ndtr
from torch import nn
from torch.distributions import Beta, Normal

BETA_EPS = 1e-5          # a Beta amplitude is kept in [eps, 1 - eps]: finite log-probabilities


def layer(n_in: int, n_out: int, gain: float = math.sqrt(2.0)) -> nn.Linear:
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, gain)
    nn.init.zeros_(lin.bias)
    return lin


class Encoder(nn.Module):
    """``obs_dim -> hidden -> ... -> embed`` with tanh: the federated part."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (128,), embed: int = 128):
        super().__init__()
        dims = (obs_dim, *hidden, embed)
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [layer(a, b), nn.Tanh()]
        self.net = nn.Sequential(*mods)
        self.embed_dim = embed

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class ActorHead(nn.Module):
    """Private Gaussian policy head: ``mu = W2 tanh(W1 h) + b``, state-independent ``log_std``.

    ``mean_init`` sets the output bias ``b``: the policy starts near that (normalised) action.

    ``beta`` (a slice of the action vector, the MTD amplitudes) makes those entries Beta
    distributed instead (:class:`BoxPolicy`): the output there is the logit of the mode ``m``
    (``mean_init`` is then the normalised mode ``2 m - 1``), with a state-independent
    concentration ``kappa = exp(log_conc)``, ``alpha = 1 + m kappa``, ``beta = 1 + (1 - m)
    kappa``. ``log_std_init`` of those entries sets ``kappa``'s start so that the amplitude's
    spread matches the Gaussian's where it can: at ``m = 1/2`` the Beta's standard deviation in
    normalised units is ``1 / sqrt(3 + kappa)``, so ``kappa0 = max(1, exp(-2 log_std) - 3)``
    (``log_std_dfacts = 0``: ``kappa0 = 1``, almost uniform). Their ``log_std`` entries are
    then unused.
    """

    def __init__(self, embed: int, act_dim: int, hidden: int = 64,
                 log_std_init: float | np.ndarray = -0.5,
                 mean_init: np.ndarray | None = None, beta: slice | None = None):
        super().__init__()
        out = layer(hidden, act_dim, 0.01)
        init = np.broadcast_to(np.asarray(log_std_init, np.float32), (act_dim,)).copy()
        self.beta = None if beta is None or beta.stop <= beta.start else beta
        bias = None if mean_init is None else np.asarray(mean_init, np.float32).copy()
        if self.beta is not None:
            n = self.beta.stop - self.beta.start
            if bias is None:
                bias = np.zeros(act_dim, np.float32)
            mode = np.clip((bias[self.beta] + 1.0) / 2.0, 1e-3, 1.0 - 1e-3)
            bias[self.beta] = np.log(mode / (1.0 - mode))
            kappa = np.maximum(1.0, np.exp(-2.0 * init[self.beta].astype(float)) - 3.0)
            self.log_conc = nn.Parameter(torch.as_tensor(np.log(kappa).astype(np.float32)
                                                         .reshape(n)))
        if bias is not None:
            with torch.no_grad():
                out.bias.copy_(torch.as_tensor(bias))
        self.net = nn.Sequential(layer(embed, hidden), nn.Tanh(), out)
        self.log_std = nn.Parameter(torch.as_tensor(init))

    def forward(self, h: torch.Tensor) -> Normal | BoxPolicy:
        mu = self.net(h)
        # no argument validation: a policy is built for every action and minibatch, and the
        # checks cost as much as the head's forward pass (actions are checked by the env)
        normal = Normal(mu, self.log_std.exp().expand_as(mu), validate_args=False)
        if self.beta is None:
            return normal
        return BoxPolicy(normal, self.beta, mu[..., self.beta],
                         self.log_conc.exp().expand_as(mu[..., self.beta]))


class BoxPolicy:
    """A Gaussian over the action vector with a slice of Beta entries in ``[-1, 1]``.

    The Beta entries live in the same normalised units as the rest (``u = 2 x - 1``, ``x`` the
    amplitude in ``[0, 1]``): their log-density is ``Beta.log_prob(x) - log 2`` and their
    entropy ``Beta.entropy() + log 2`` (the change of variables). A Beta puts no mass outside
    the box, so, unlike a clipped Gaussian, it gains no entropy from spreading past a bound:
    to act at the bound it has to concentrate there, and its mode (the deterministic action)
    then approaches the bound. ``logit`` is the mode's logit, ``conc`` the concentration.

    The interface is the one the learner uses of a ``Normal``: ``log_prob`` and ``entropy``
    per entry, :meth:`deterministic` (the Gaussian's mean, the Beta's mode) and
    :meth:`from_noise`, a draw from standard normal ``noise`` (the Beta entries through the
    normal CDF and the Beta's inverse CDF): one normal number per entry, as for the Gaussian,
    so the random streams of a run do not depend on the head.
    """

    def __init__(self, normal: Normal, sl: slice, logit: torch.Tensor, conc: torch.Tensor):
        self.normal, self.sl = normal, sl
        mode = torch.sigmoid(logit)
        self.alpha = 1.0 + mode * conc
        self.beta_ = 1.0 + (1.0 - mode) * conc
        self.mode = mode
        self.beta = Beta(self.alpha, self.beta_, validate_args=False)

    def _x(self, a: torch.Tensor) -> torch.Tensor:
        return ((a[..., self.sl] + 1.0) / 2.0).clamp(BETA_EPS, 1.0 - BETA_EPS)

    def log_prob(self, a: torch.Tensor) -> torch.Tensor:
        lp = self.normal.log_prob(a)
        lb = self.beta.log_prob(self._x(a)) - math.log(2.0)
        return torch.cat([lp[..., :self.sl.start], lb, lp[..., self.sl.stop:]], dim=-1)

    def entropy(self) -> torch.Tensor:
        e = self.normal.entropy()
        eb = self.beta.entropy() + math.log(2.0)
        return torch.cat([e[..., :self.sl.start], eb, e[..., self.sl.stop:]], dim=-1)

    def deterministic(self) -> torch.Tensor:
        u = self.normal.mean.clone()
        u[..., self.sl] = 2.0 * self.mode.clamp(BETA_EPS, 1.0 - BETA_EPS) - 1.0
        return u

    def from_noise(self, noise: torch.Tensor) -> torch.Tensor:
        a = (self.normal.mean + self.normal.stddev * noise).detach().clone()
        p = ndtr(noise[..., self.sl].detach().double().numpy())
        x = betaincinv(self.alpha.detach().double().numpy(),
                       self.beta_.detach().double().numpy(), p)
        x = np.clip(x, BETA_EPS, 1.0 - BETA_EPS)
        a[..., self.sl] = torch.as_tensor(2.0 * x - 1.0, dtype=a.dtype)
        return a


def deterministic_action(dist: Normal | BoxPolicy) -> torch.Tensor:
    """The deterministic (deployed) action: the Gaussian's mean, a Beta entry's mode."""
    return dist.deterministic() if isinstance(dist, BoxPolicy) else dist.mean


def sample_action(dist: Normal | BoxPolicy, noise: torch.Tensor) -> torch.Tensor:
    """A draw from the policy given standard normal ``noise`` of the action's shape (for a
    Gaussian exactly ``mean + std * noise``, as before the Beta head existed)."""
    if isinstance(dist, BoxPolicy):
        return dist.from_noise(noise)
    return dist.mean + dist.stddev * noise


class CriticHead(nn.Module):
    """Private value head."""

    def __init__(self, n_in: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(layer(n_in, hidden), nn.Tanh(), layer(hidden, 1, 1.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


class ActorCritic(nn.Module):
    """Encoder + private actor and critic heads of one microgrid (or of one gym agent).

    ``critic_inputs`` is 1 for the paper's private critic (the MG's own embedding) or the
    number of microgrids for a centralised critic that reads the embeddings of every MG's
    observation (through this MG's encoder).
    """

    def __init__(self, obs_dim: int, act_dim: int, *, hidden: tuple[int, ...] = (128,),
                 embed: int = 128, head_hidden: int = 64,
                 log_std_init: float | np.ndarray = -0.5, critic_inputs: int = 1,
                 mean_init: np.ndarray | None = None, beta: slice | None = None):
        super().__init__()
        self.encoder = Encoder(obs_dim, hidden, embed)
        self.actor = ActorHead(embed, act_dim, head_hidden, log_std_init, mean_init, beta)
        self.critic = CriticHead(embed * critic_inputs, head_hidden)
        self.obs_dim, self.act_dim, self.critic_inputs = obs_dim, act_dim, critic_inputs

    def value(self, obs: torch.Tensor, critic_obs: torch.Tensor | None = None) -> torch.Tensor:
        """``V`` of ``obs`` (``critic_obs``: ``(batch, M, obs_dim)`` for a central critic)."""
        if self.critic_inputs == 1:
            return self.critic(self.encoder(obs))
        emb = self.encoder(critic_obs)                       # (batch, M, embed)
        return self.critic(emb.flatten(start_dim=-2))

    def act(self, obs: torch.Tensor, generator: torch.Generator | None = None,
            deterministic: bool = False, critic_obs: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample (or take the mean of) the policy: ``(action, log_prob, value)``."""
        h = self.encoder(obs)
        dist = self.actor(h)
        if deterministic:
            a = deterministic_action(dist)
        else:
            mean = dist.normal.mean if isinstance(dist, BoxPolicy) else dist.mean
            noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
            a = sample_action(dist, noise)
        v = self.critic(h) if self.critic_inputs == 1 else self.value(obs, critic_obs)
        return a, dist.log_prob(a).sum(-1), v

    def evaluate(self, obs: torch.Tensor, action: torch.Tensor,
                 critic_obs: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(log_prob, entropy, value)`` of given actions (the PPO update's forward pass)."""
        h = self.encoder(obs)
        dist = self.actor(h)
        v = self.critic(h) if self.critic_inputs == 1 else self.value(obs, critic_obs)
        return dist.log_prob(action).sum(-1), dist.entropy().sum(-1), v


class ActionMap:
    """How one microgrid's normalised action reaches the environment.

    Every entry is clipped to ``[-1, 1]`` and mapped affinely onto ``[low, high]``
    (:func:`to_env_action`), except the D-FACTS set-points when ``amplitude`` names them: there
    the policy chooses each device's *amplitude* ``(u + 1) / 2`` of its range and the actuator
    draws the direction, ``+-1`` with equal odds, every step (``dx = s * amplitude * dx_max``).
    Why: a moving-target defence must be unpredictable to be one (a set-point the attacker can
    learn is a new static topology); the value of MTD to the operator is symmetric in its sign,
    so a Gaussian mean over signed set-points sits at the saddle 0 and learns the magnitude only
    through its spread; and the amplitude carries the cost (``w_mtd``). The draw is an
    independent coin, not part of the learned distribution, so PPO's log-probabilities are those
    of ``u``. ``max_mtd`` is this map at amplitude 1. ``shared``: one amplitude for all of the
    microgrid's devices (one policy entry instead of one per device).
    """

    def __init__(self, low: np.ndarray, high: np.ndarray, amplitude: slice | None = None,
                 shared: bool = False):
        self.low = np.asarray(low, float)
        self.high = np.asarray(high, float)
        self.amplitude = amplitude
        self.shared = bool(shared) and amplitude is not None
        if amplitude is not None and not np.allclose(self.low[amplitude], -self.high[amplitude]):
            raise ValueError("amplitude entries need symmetric bounds (low = -high)")
        n = 0 if amplitude is None else amplitude.stop - amplitude.start
        # where the D-FACTS amplitudes sit in the policy's own action vector
        self.mtd = None if amplitude is None else \
            slice(amplitude.start, amplitude.start + (1 if self.shared else n))
        self._n_mtd = n

    @property
    def size(self) -> int:
        """The policy's action size (one entry fewer per extra device when ``shared``)."""
        return self.low.size - (self._n_mtd - 1 if self.shared and self._n_mtd else 0)

    def _expand(self, u: np.ndarray) -> np.ndarray:
        if not self.shared or not self._n_mtd:
            return u
        i = self.amplitude.start
        return np.concatenate([u[:i], np.repeat(u[i], self._n_mtd), u[i + 1:]])

    def to_env(self, u: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The physical action of normalised ``u``; ``rng`` draws the D-FACTS directions
        (required when ``amplitude`` is set)."""
        u = np.asarray(u, float)
        if u.size != self.size:
            raise ValueError(f"the policy's action has {u.size} entries, the map {self.size}")
        u = self._expand(u)
        out = to_env_action(u, self.low, self.high)
        if self.amplitude is not None:
            if rng is None:
                raise ValueError("an amplitude action map needs a generator for the directions")
            sl = self.amplitude
            amp = 0.5 * (np.clip(u[sl], -1.0, 1.0) + 1.0)
            signs = np.where(rng.random(amp.size) < 0.5, -1.0, 1.0)
            out[sl] = signs * amp * self.high[sl]
        return out

    def status_quo(self) -> np.ndarray:
        """The normalised action of doing nothing: no MTD, no BES or tie request, connected."""
        u = from_env_action(np.zeros(self.low.size), self.low, self.high)
        if self.amplitude is not None:
            u[self.amplitude] = -1.0
        if self.shared and self._n_mtd:
            i = self.amplitude.start
            u = np.concatenate([u[:i + 1], u[self.amplitude.stop:]])
        return u


def to_env_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """A normalised action (any real vector) clipped to ``[-1, 1]`` and mapped onto
    ``[low, high]``."""
    u = np.clip(np.asarray(a, float), -1.0, 1.0)
    return low + 0.5 * (u + 1.0) * (high - low)


def from_env_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The normalised action of a physical one (the inverse of :func:`to_env_action`)."""
    span = np.where(high > low, high - low, 1.0)
    return 2.0 * (np.asarray(a, float) - low) / span - 1.0


def encoder_vector(model: ActorCritic) -> np.ndarray:
    """The encoder's parameters as one flat float32 vector (the federated upload)."""
    return torch.nn.utils.parameters_to_vector(model.encoder.parameters()).detach().numpy() \
        .astype(np.float32)


def load_encoder_vector(model: ActorCritic, vec: np.ndarray) -> None:
    """Overwrite the encoder's parameters with a flat vector (the broadcast)."""
    t = torch.as_tensor(np.asarray(vec, np.float32))
    n = sum(p.numel() for p in model.encoder.parameters())
    if t.numel() != n:
        raise ValueError(f"encoder vector has {t.numel()} entries, the encoder {n}")
    # copied into the parameters' own storage (vector_to_parameters would make them views of
    # the caller's array, and training would then write into it)
    with torch.no_grad():
        start = 0
        for p in model.encoder.parameters():
            p.copy_(t[start:start + p.numel()].view_as(p))
            start += p.numel()
