"""Gymnasium environments: one id per bundled walker, and ``mtnerve/Walker-v0`` for any MJCF body."""

from __future__ import annotations

import gymnasium as gym

from mtnerve.envs.batched import WalkerBatch
from mtnerve.envs.walker_env import WalkerEnv
from mtnerve.walkers import WALKER_SPECS

EPISODE_STEPS = 1000
GENERIC_ENV_ID = "mtnerve/Walker-v0"


def env_id(walker: str) -> str:
    """The gymnasium id of a bundled walker: ``"Hopper"`` → ``"mtnerve/Walker-Hopper-v0"``."""
    return WALKER_SPECS[walker].env_id


def register_envs() -> None:
    """Register every id once (importing :mod:`mtnerve` calls this)."""
    entry = "mtnerve.envs.walker_env:WalkerEnv"
    for name, spec in WALKER_SPECS.items():
        if spec.env_id not in gym.registry:
            gym.register(spec.env_id, entry_point=entry, max_episode_steps=EPISODE_STEPS, kwargs={"walker": name})
    if GENERIC_ENV_ID not in gym.registry:
        gym.register(GENERIC_ENV_ID, entry_point=entry, max_episode_steps=EPISODE_STEPS)


__all__ = ["WalkerEnv", "WalkerBatch", "register_envs", "env_id", "EPISODE_STEPS", "GENERIC_ENV_ID"]
