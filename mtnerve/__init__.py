"""mtnerve: one shared, morphology-agnostic graph policy trained on many robot bodies at once."""

import os

# Headless rendering: EGL works on machines without a display (osmesa and glfw do not here).
# Set before MuJoCo is first imported; a user's own MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")

# ruff: noqa: E402

from mtnerve.envs import GENERIC_ENV_ID, WalkerEnv, env_id, register_envs
from mtnerve.morphology import Morphology, MorphologyError
from mtnerve.walkers import WALKER_SPECS, WALKERS

register_envs()

__version__ = "0.1.0"


def __getattr__(name: str):
    # load_policy pulls in torch and the models; keep `import mtnerve` (env registration) light.
    if name == "load_policy":
        from mtnerve.inference import load_policy

        return load_policy
    raise AttributeError(f"module 'mtnerve' has no attribute {name!r}")


__all__ = [
    "load_policy",
    "Morphology",
    "MorphologyError",
    "WalkerEnv",
    "WALKERS",
    "WALKER_SPECS",
    "env_id",
    "GENERIC_ENV_ID",
]
