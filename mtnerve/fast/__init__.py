"""mtnerve's optional fast backend: fused C++ CPU kernels for NerveNet's default propagation step and the
PPO update, at the bottom of the package (it imports nothing of mtnerve but the torch-level precision flags).

One convention for every fast function: the caller asks whether it is available for these settings and
tensors (``propagation.supports``, ``ppo.loss_supports``, ``ppo.clip_adam_supports``; ``available()`` for
the backend as a whole) and otherwise runs its own reference PyTorch math, which lives in the layer that owns
it. ``MTNERVE_KERNELS`` picks the path (:mod:`mtnerve.fast.build`).
"""

from mtnerve.fast import build, ppo, propagation
from mtnerve.fast.build import MODES, KernelBuildError, available, mode, set_mode

__all__ = ["MODES", "KernelBuildError", "available", "build", "mode", "ppo", "propagation", "set_mode"]
