"""Generalised advantage estimation with terminations and time-limit truncations kept apart.

For step ``t`` of environment ``e`` (all arrays ``(T, E)``)::

    next_value_t = 0                  if the episode terminated at t (a real end)
                 = V(final obs_t)      if it was truncated at t (time limit: bootstrap, not an end)
                 = V(s_{t+1})          otherwise (values[t + 1], or last_values after the last step)
    δ_t = r_t + γ · next_value_t − V(s_t)
    A_t = δ_t + γλ · (1 − done_t) · A_{t+1},   done_t = terminated_t or truncated_t
    R_t = A_t + V(s_t)                 (the value target)
"""

from __future__ import annotations

import torch
from torch import Tensor


def compute_gae(
    rewards: Tensor,
    values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    final_values: Tensor,
    last_values: Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[Tensor, Tensor]:
    """rewards, values, final_values: ``(T, E)`` float; terminated, truncated: ``(T, E)`` bool;
    last_values: ``(E,)`` = V(obs after the last step). Returns ``(advantages, returns)``, each ``(T, E)``.

    ``final_values[t]`` is read only where ``truncated[t]`` (and not ``terminated[t]``).
    """
    T = rewards.shape[0]
    next_values = torch.cat([values[1:], last_values.unsqueeze(0)], 0)
    next_values = torch.where(truncated, final_values, next_values)
    next_values = torch.where(terminated, torch.zeros_like(next_values), next_values)
    deltas = rewards + gamma * next_values - values
    carry = gamma * gae_lambda * (~(terminated | truncated)).to(rewards.dtype)
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(last_values)
    for t in range(T - 1, -1, -1):
        last = deltas[t] + carry[t] * last
        advantages[t] = last
    return advantages, advantages + values
