"""The learner (torch): the shared encoder and private heads of every microgrid
(:mod:`fedrl.agent.networks`), the running observation normaliser
(:mod:`fedrl.agent.normalizer`), PPO's rollout buffer, GAE and clipped update
(:mod:`fedrl.agent.ppo`), whole episodes under every microgrid's policy
(:mod:`fedrl.agent.rollout`), and N copies of the cluster environment in worker processes that
run them and the clients' PPO updates (:mod:`fedrl.agent.vector`).

Nothing here knows about federation or run folders: :mod:`fedrl.train` composes these pieces
into Algorithm 1.
"""
