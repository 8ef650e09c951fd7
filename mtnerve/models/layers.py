"""Small building blocks shared by the models: orthogonally initialised tanh MLPs.

Initialisation follows the PPO practice the project's anchors name (CleanRL / SB3): orthogonal weights,
zero biases, gain sqrt(2) on hidden layers, 0.01 on the policy's output layer, 1.0 on the value's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from torch import nn

HIDDEN_GAIN = math.sqrt(2.0)
POLICY_GAIN = 0.01
VALUE_GAIN = 1.0


def ortho_linear(n_in: int, n_out: int, gain: float = HIDDEN_GAIN, bias: bool = True) -> nn.Linear:
    """``nn.Linear`` with orthogonal weights of this gain and zero bias."""
    layer = nn.Linear(n_in, n_out, bias=bias)
    nn.init.orthogonal_(layer.weight, gain)
    if bias:
        nn.init.zeros_(layer.bias)
    return layer


def mlp(
    n_in: int,
    hidden: Sequence[int],
    n_out: int,
    *,
    out_gain: float = HIDDEN_GAIN,
    out_activation: bool = False,
) -> nn.Sequential:
    """``n_in → hidden[0] → ... → n_out`` with tanh between layers (and after the last if
    ``out_activation``): ``(..., n_in) → (..., n_out)``."""
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [ortho_linear(width, h), nn.Tanh()]
        width = h
    layers.append(ortho_linear(width, n_out, out_gain))
    if out_activation:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)
