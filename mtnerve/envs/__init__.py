"""Gymnasium environments: one id per bundled walker, one per generated family body
(``mtnerve/Centipede-8-v0``, ``mtnerve/CpCentipede-8-v0``, ``mtnerve/Snake-4-v0``: :mod:`mtnerve.bodies`),
and ``mtnerve/Walker-v0`` for any MJCF body."""

from __future__ import annotations

import gymnasium as gym

from mtnerve.bodies import body_spec, family_env_ids
from mtnerve.envs.batched import WalkerBatch
from mtnerve.envs.walker_env import WalkerEnv
from mtnerve.walkers import WALKER_SPECS

EPISODE_STEPS = 1000
GENERIC_ENV_ID = "mtnerve/Walker-v0"
_ENTRY = "mtnerve.envs.walker_env:WalkerEnv"


def env_id(walker: str) -> str:
    """The gymnasium id of a bundled walker (``"Hopper"`` → ``"mtnerve/Walker-Hopper-v0"``) or of a
    family body (``"Centipede-8"`` → ``"mtnerve/Centipede-8-v0"``, registered here if it is larger
    than the sizes registered at import). An unknown body or unsupported size raises, naming it."""
    if walker in WALKER_SPECS:
        return WALKER_SPECS[walker].env_id
    spec = body_spec(walker)
    if spec.env_id not in gym.registry:
        gym.register(spec.env_id, entry_point=_ENTRY, max_episode_steps=EPISODE_STEPS, kwargs={"walker": walker})
    return spec.env_id


def register_envs() -> None:
    """Register every id once (importing :mod:`mtnerve` calls this). The family ids go up to
    ``mtnerve.bodies.REGISTERED_UP_TO`` for every N, unsupported ones included: making one of those
    raises the family's error naming the size (gymnasium would only say the id does not exist)."""
    entry = _ENTRY
    for name, spec in WALKER_SPECS.items():
        if spec.env_id not in gym.registry:
            gym.register(spec.env_id, entry_point=entry, max_episode_steps=EPISODE_STEPS, kwargs={"walker": name})
    if GENERIC_ENV_ID not in gym.registry:
        gym.register(GENERIC_ENV_ID, entry_point=entry, max_episode_steps=EPISODE_STEPS)
    for gym_id, name in family_env_ids():
        if gym_id not in gym.registry:
            gym.register(gym_id, entry_point=entry, max_episode_steps=EPISODE_STEPS, kwargs={"walker": name})


__all__ = ["WalkerEnv", "WalkerBatch", "register_envs", "env_id", "EPISODE_STEPS", "GENERIC_ENV_ID"]
