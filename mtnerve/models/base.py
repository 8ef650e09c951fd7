"""The interface every policy/value model implements, so PPO, evaluation and checkpoints never
need to know which model they hold.

Observations and actions travel as *groups*: one group per body present in a call, each a tensor
with one row per sample of that body. A rollout step calls with one group per task (all environments
of that body); a PPO minibatch calls with one group per task present in it (samples of mixed time
steps). A model batches all groups into one forward pass internally.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor, nn

from mtnerve.morphology import Morphology

Body = int | Morphology  # a task index into ``model.morphologies``, or any body for zero-shot use


@dataclass
class PolicyOutput:
    """Per group ``i`` with ``k_i`` samples of a body with ``A_i`` actuators:

    mean: ``(k_i, A_i)`` action means in the body's actuator order.
    log_std: ``(A_i,)`` state-independent log standard deviations.
    value: ``(k_i,)`` state values, or ``None`` when not asked for. A model whose value function is
        per task (NerveNet with ``value="mlp"``) puts ``None`` in the list for a group whose body it
        was not built for, and tensors for the others.
    """

    mean: list[Tensor]
    log_std: list[Tensor]
    value: list[Tensor | None] | None


class Policy(nn.Module, ABC):
    """A Gaussian policy and a value function over one or many bodies.

    ``morphologies`` are the training bodies; task ``i`` is ``morphologies[i]``.
    Subclasses set :attr:`supports_unseen_bodies`.
    """

    supports_unseen_bodies: ClassVar[bool] = False
    #: Dotted names of the ModuleLists/ParameterLists indexed by task (entry ``i`` belongs to
    #: ``morphologies[i]``): what ``--init-from`` maps between runs by body rather than by index.
    per_task: ClassVar[tuple[str, ...]] = ()
    #: Dotted names of the modules only the value function reads (the action distribution does not
    #: depend on them): what a value warm-up (``ppo.value_warmup_iterations``) trains.
    value_modules: ClassVar[tuple[str, ...]] = ()

    def __init__(self, morphologies: Sequence[Morphology]) -> None:
        super().__init__()
        self.morphologies: list[Morphology] = list(morphologies)

    @abstractmethod
    def forward(self, obs: Sequence[Tensor], bodies: Sequence[Body], with_value: bool = True) -> PolicyOutput:
        """obs[i]: ``(k_i, obs_dim_i)`` normalised flat observations of body ``bodies[i]``."""

    def is_value_parameter(self, name: str) -> bool:
        """Whether parameter ``name`` (as ``named_parameters`` gives it) belongs to :attr:`value_modules`."""
        return any(in_module(name, m) for m in self.value_modules)

    def resolve(self, body: Body) -> tuple[int | None, Morphology]:
        """``(task index or None, morphology)`` for a task index or a Morphology."""
        if isinstance(body, Morphology):
            for i, m in enumerate(self.morphologies):
                if m is body:
                    return i, m
            return None, body
        return int(body), self.morphologies[int(body)]


def in_module(key: str, module: str) -> bool:
    """Whether parameter ``key`` (a ``named_parameters`` name) is ``module`` or lies inside it."""
    return key == module or key.startswith(module + ".")


def gaussian_log_prob(mean: Tensor, log_std: Tensor, action: Tensor) -> Tensor:
    """Log density of ``action`` under a diagonal Gaussian, summed over the last dim: ``(k, A) → (k,)``."""
    z = (action - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Entropy of a diagonal Gaussian with these log stds (state-independent): ``(A,) → ()``."""
    return (log_std + 0.5 * (1.0 + math.log(2 * math.pi))).sum(-1)
