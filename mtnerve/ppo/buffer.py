"""Preallocated rollout storage for many bodies at once.

Observations and actions differ in width between bodies, so they are kept per task:
``obs[i]: (T, n, obs_dim_i)``, ``actions[i]: (T, n, act_dim_i)``. Everything scalar per sample is
one ``(T, E)`` tensor over all ``E = num_tasks · n`` environments (env ``e`` is env ``e % n`` of task
``e // n``), so GAE runs once for every body.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class TaskBatch:
    """The flattened samples of one task for the PPO update; ``N = steps · n`` rows."""

    obs: Tensor  # (N, obs_dim) normalised observations, as the policy saw them
    actions: Tensor  # (N, act_dim) sampled (unclipped) actions
    logprobs: Tensor  # (N,)
    values: Tensor  # (N,)
    advantages: Tensor  # (N,)
    returns: Tensor  # (N,)


class RolloutBuffer:
    def __init__(self, num_steps: int, envs_per_task: int, obs_dims: list[int], act_dims: list[int]) -> None:
        self.num_steps, self.n = num_steps, envs_per_task
        self.num_tasks = len(obs_dims)
        E = self.num_tasks * envs_per_task
        self.obs = [torch.zeros(num_steps, envs_per_task, d) for d in obs_dims]
        self.actions = [torch.zeros(num_steps, envs_per_task, a) for a in act_dims]
        self.logprobs = torch.zeros(num_steps, E)
        self.rewards = torch.zeros(num_steps, E)
        self.values = torch.zeros(num_steps, E)
        self.final_values = torch.zeros(num_steps, E)
        self.terminated = torch.zeros(num_steps, E, dtype=torch.bool)
        self.truncated = torch.zeros(num_steps, E, dtype=torch.bool)
        self.last_values = torch.zeros(E)
        self.advantages = torch.zeros(num_steps, E)
        self.returns = torch.zeros(num_steps, E)
        self.steps = num_steps  # filled length (the last iteration of a run may be shorter)

    def task_batches(self) -> list[TaskBatch]:
        """Per task, the first ``self.steps`` rows flattened to ``(steps · n, ...)``."""
        T, n = self.steps, self.n
        out = []
        for i in range(self.num_tasks):
            cols = slice(i * n, (i + 1) * n)
            out.append(
                TaskBatch(
                    obs=self.obs[i][:T].reshape(T * n, -1),
                    actions=self.actions[i][:T].reshape(T * n, -1),
                    logprobs=self.logprobs[:T, cols].reshape(-1),
                    values=self.values[:T, cols].reshape(-1),
                    advantages=self.advantages[:T, cols].reshape(-1),
                    returns=self.returns[:T, cols].reshape(-1),
                )
            )
        return out
