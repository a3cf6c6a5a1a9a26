"""Public path of the PPO learner: :func:`train_gym` and the pieces of
:mod:`fedrl.agent.ppo`."""

from fedrl.agent.ppo import (
    PPOConfig,
    RolloutBuffer,
    clipped_loss,
    compute_gae,
    make_optimizer,
    ppo_update,
    train_gym,
)

__all__ = ["PPOConfig", "RolloutBuffer", "clipped_loss", "compute_gae", "make_optimizer",
           "ppo_update", "train_gym"]
