"""Soft Actor-Critic over one body or several: the replay buffer, the squashed-Gaussian actor, the twin critics,
and the update whose math :mod:`mtnerve.sac.sac` writes out line by line."""

from mtnerve.sac.buffer import ReplayBuffer
from mtnerve.sac.sac import (
    SAC,
    MLPActor,
    MLPActors,
    SACHyper,
    TwinQ,
    actor_loss,
    alpha_loss,
    clamp_log_std,
    critic_loss,
    critic_target,
    polyak_update,
    squashed_gaussian_sample,
)

__all__ = [
    "SAC",
    "MLPActor",
    "MLPActors",
    "ReplayBuffer",
    "SACHyper",
    "TwinQ",
    "actor_loss",
    "alpha_loss",
    "clamp_log_std",
    "critic_loss",
    "critic_target",
    "polyak_update",
    "squashed_gaussian_sample",
]
