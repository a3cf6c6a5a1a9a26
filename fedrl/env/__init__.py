"""The cluster environment: a PettingZoo ``ParallelEnv`` over interconnected microgrids under
FDI attack (:mod:`fedrl.env.core`), its configuration and reward weights
(:mod:`fedrl.env.config`), the operator's belief and billing (:mod:`fedrl.env.operator`), the
observation features (:mod:`fedrl.env.features`) and the scripted baseline policies
(:mod:`fedrl.env.policies`)."""

from fedrl.env.config import EnvConfig, RewardWeights, default_detector
from fedrl.env.core import STAGES, MicrogridClusterEnv, make_env

__all__ = ["STAGES", "EnvConfig", "MicrogridClusterEnv", "RewardWeights", "default_detector",
           "make_env"]
