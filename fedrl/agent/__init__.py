"""The learner (torch): the shared encoder and private heads of every microgrid
(:mod:`fedrl.agent.networks`), the running observation normaliser
(:mod:`fedrl.agent.normalizer`), PPO's rollout buffer, GAE and clipped update
(:mod:`fedrl.agent.ppo`), and N copies of the cluster environment stepped in lockstep in
worker processes (:mod:`fedrl.agent.vector`).

Nothing here knows about federation or run folders: :mod:`fedrl.train` composes these pieces
into Algorithm 1.
"""
