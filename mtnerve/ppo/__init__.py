"""Multi-task PPO: rollouts over many bodies, GAE, normalisation, and the clipped update."""

from mtnerve.ppo.buffer import RolloutBuffer, TaskBatch
from mtnerve.ppo.gae import compute_gae
from mtnerve.ppo.normalizer import ObsNormalizer, RewardScaler, RunningMeanStd
from mtnerve.ppo.ppo import NonFiniteError, PPOUpdater, explained_variance, ppo_loss
from mtnerve.ppo.rollout import collect_rollout

__all__ = [
    "NonFiniteError",
    "ObsNormalizer",
    "PPOUpdater",
    "RewardScaler",
    "RolloutBuffer",
    "RunningMeanStd",
    "TaskBatch",
    "collect_rollout",
    "compute_gae",
    "explained_variance",
    "ppo_loss",
]
