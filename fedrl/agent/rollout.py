"""Acting: whole episodes of the cluster environment under every microgrid's current policy.

:func:`collect_episodes` is one environment copy's share of a round's rollouts. It runs where the
environment lives: in this process with one copy, inside each worker of
:class:`fedrl.agent.vector.VectorCluster` with several, so that the worker chooses its own
actions and the trainer only sends the policies at the start and receives the transitions at
the end. (With the trainer choosing every action, each copy waited for its turn at the
trainer after every step: on 2 cores a round's rollouts took 2.1 s of wall time for 1.2 s of
stepping per copy.)

Everything random is passed in as seeds (:class:`EpisodeSpec`): the episode's reset, each
microgrid's action noise and its D-FACTS direction coins. Every copy's actions depend only on
its own observations and those streams, and every action is one forward pass of batch 1, so
the transitions are bit for bit the same whichever process runs them and however many copies
share the episodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from fedrl.agent.networks import ActionMap, ActorCritic, sample_action
from fedrl.agent.normalizer import RunningMeanStd
from fedrl.agent.ppo import RolloutBuffer


@dataclass
class AgentPolicy:
    """What acting needs of one microgrid's learner (no optimiser: this travels to workers)."""

    name: str
    index: int
    model: ActorCritic
    obs_rms: RunningMeanStd
    action_map: ActionMap

    @property
    def act_dim(self) -> int:
        return self.action_map.size


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of a round: its number in the round (recorded in every step's infos), the
    environment's reset seed, and per microgrid index the seeds of its action noise and of its
    D-FACTS direction coins."""

    episode: int
    seed: int
    action_seeds: dict[int, int]
    coin_seeds: dict[int, int]


@dataclass
class Episode:
    """One episode's transitions per microgrid index: the buffer (ended, bootstrapped from
    ``V`` of the last observation at the K-step truncation), the slimmed infos of every step
    (with ``episode``), and the raw observations the policy saw."""

    buffers: dict[int, RolloutBuffer]
    infos: dict[int, list[dict]]
    raw: dict[int, list[np.ndarray]]


def act(p: AgentPolicy, x: np.ndarray, cobs: np.ndarray | None,
        gen: torch.Generator) -> tuple[np.ndarray, float, float]:
    """Sample policy ``p``'s action for its normalised observation ``x`` (and, with the
    central critic, every MG's, ``cobs``): a forward pass of batch 1, since a batched pass
    would round differently and the number of copies must not change a bit of the result.
    Returns the action, its log-probability and the value."""
    with torch.no_grad():
        xt = torch.as_tensor(x)[None]
        h = p.model.encoder(xt)
        dist = p.model.actor(h)
        a = sample_action(dist, torch.randn(p.act_dim, generator=gen))
        logp = float(dist.log_prob(a).sum(-1)[0])
        v = p.model.critic(h) if cobs is None else \
            p.model.value(xt, torch.as_tensor(cobs)[None])
    return a[0].numpy(), logp, float(v[0])


def collect_episodes(env, policies: Sequence[AgentPolicy], specs: Sequence[EpisodeSpec],
                     k_steps: int, central: bool = False,
                     info_keys: tuple[str, ...] | None = None,
                     torch_threads: int = 1) -> list[Episode]:
    """The episodes ``specs`` on ``env``, in order, each ``k_steps`` long, every microgrid of
    ``policies`` sampling its own policy on its own normalised observation (with
    ``central``, the critic reads every MG's). ``info_keys`` keeps only those entries of each
    step's infos. The policies' normalisers are read, never updated (that is the learner's
    step, after the round)."""
    torch.set_num_threads(torch_threads)   # this thread's count: the same numbers everywhere
    agents = list(env.possible_agents)
    return [_episode(env, policies, agents, spec, k_steps, central, info_keys)
            for spec in specs]


def _episode(env, policies: Sequence[AgentPolicy], agents: list[str], spec: EpisodeSpec,
             k_steps: int, central: bool, info_keys) -> Episode:
    obs, _ = env.reset(seed=spec.seed)
    gens = {p.index: torch.Generator().manual_seed(spec.action_seeds[p.index])
            for p in policies}
    coins = {p.index: np.random.default_rng(spec.coin_seeds[p.index]) for p in policies}
    out = Episode({p.index: RolloutBuffer() for p in policies},
                  {p.index: [] for p in policies}, {p.index: [] for p in policies})
    for _ in range(k_steps):
        actions, pending = {}, []
        for p in policies:
            x = p.obs_rms.normalize(obs[p.name])
            cobs = np.stack([p.obs_rms.normalize(obs[b]) for b in agents]) if central else None
            a, logp, v = act(p, x, cobs, gens[p.index])
            actions[p.name] = p.action_map.to_env(a, coins[p.index])
            out.raw[p.index].append(np.asarray(obs[p.name]))
            pending.append((p, x, a, logp, v, cobs))
        obs, rew, term, _, info = env.step(actions)
        for p, x, a, logp, v, cobs in pending:
            out.buffers[p.index].add(obs=x, action=a, logprob=logp, reward=rew[p.name],
                                     value=v, terminated=term[p.name], critic_obs=cobs)
            step_info = info[p.name] if info_keys is None else \
                {k: info[p.name][k] for k in info_keys if k in info[p.name]}
            out.infos[p.index].append(step_info | {"episode": spec.episode})
    for p in policies:                      # bootstrap at the K-step truncation
        x = torch.as_tensor(p.obs_rms.normalize(obs[p.name]))[None]
        with torch.no_grad():
            if central:
                cobs = np.stack([p.obs_rms.normalize(obs[b]) for b in agents])
                last = p.model.value(x, torch.as_tensor(cobs)[None])
            else:
                last = p.model.value(x)
        out.buffers[p.index].end_episode(float(last[0]))
    return out
