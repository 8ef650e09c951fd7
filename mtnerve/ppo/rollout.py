"""Rollout collection: every environment of every body, one batched policy forward per control step.

The envs are the run's :class:`~mtnerve.envs.group.TaskEnvs` (one group per body), stepped by an
:class:`~mtnerve.envs.group.EnvStepper`; this module fills a :class:`~mtnerve.ppo.buffer.RolloutBuffer`
from them and the policy.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from mtnerve.envs.group import EnvStepper, Episode, TaskEnvs
from mtnerve.models.base import Policy, gaussian_log_prob
from mtnerve.ppo.buffer import RolloutBuffer
from mtnerve.ppo.normalizer import ObsNormalizer, RewardScaler


@dataclass
class RolloutTimes:
    env_s: float = 0.0
    policy_s: float = 0.0
    episodes: list[Episode] = field(default_factory=list)
    # (control step, body, env of the body) of each of ``episodes``: the order they finished in
    episode_keys: list[tuple[int, int, int]] = field(default_factory=list)


@dataclass(frozen=True)
class EnvShare:
    """A data-parallel rank's envs of each body: run-wide envs ``first … first + count − 1`` of ``total``.

    Every rank draws the exploration noise of *all* ``total`` envs from a generator in the same
    state on every rank (the one process's), and uses its own rows: so K ranks act with exactly the
    noise one process holding every env would draw, each env's its own."""

    first: int
    count: int
    total: int

    def noise(self, like: Tensor) -> Tensor:
        """Standard normal noise for this rank's ``like`` ``(count, A)``: rows ``first …`` of a ``(total, A)`` draw."""
        full = torch.randn(self.total, *like.shape[1:], dtype=like.dtype, device=like.device)
        return full[self.first : self.first + self.count]


def sample_actions(policy: Policy, obs: list[Tensor], bodies: Sequence[int], share: EnvShare | None = None):
    """One forward for all groups: ``(actions, logprobs, values)`` per group, shapes ``(k, A)``, ``(k,)``, ``(k,)``;
    ``share``: a data-parallel rank's rows of the run-wide noise (by default noise for ``k`` rows)."""
    out = policy(obs, list(bodies), with_value=True)
    actions, logprobs = [], []
    for mean, log_std in zip(out.mean, out.log_std):
        noise = torch.randn_like(mean) if share is None else share.noise(mean)
        a = mean + noise * log_std.exp()
        actions.append(a)
        logprobs.append(gaussian_log_prob(mean, log_std, a))
    return actions, logprobs, out.value


def collect_rollout(
    policy: Policy,
    tasks: list[TaskEnvs],
    buffer: RolloutBuffer,
    obs_norm: ObsNormalizer | None,
    reward_scaler: RewardScaler | None,
    num_steps: int,
    stepper: EnvStepper | None = None,
    device: torch.device | None = None,
    share: EnvShare | None = None,
) -> RolloutTimes:
    """Fill the first ``num_steps`` rows of ``buffer`` from the environments' current state, stepping
    the envs with ``stepper`` (by default one thread). The policy's forwards run on ``device`` (its
    own, by default the CPU); the envs, normalisers and buffer stay on the CPU. ``share``: this
    process's envs of a data-parallel run (see :class:`EnvShare`)."""
    dev = device if device is not None else torch.device("cpu")
    times = RolloutTimes()
    stepper = stepper if stepper is not None else EnvStepper(tasks)
    morphs = [t.morphology for t in tasks]
    n = buffer.n
    bodies = list(range(len(tasks)))

    def normalize(raw: list[Tensor], update: bool) -> list[Tensor]:
        if obs_norm is None:
            return raw
        if update:
            obs_norm.update(raw, morphs)
        return [obs_norm.normalize(x, m) for x, m in zip(raw, morphs)]

    buffer.steps = num_steps
    buffer.final_values[:num_steps] = 0.0
    with torch.inference_mode():
        for t in range(num_steps):
            t0 = time.perf_counter()
            obs = normalize([torch.from_numpy(task.obs) for task in tasks], update=True)
            actions, logprobs, values = (
                [y.cpu() for y in ys] for ys in sample_actions(policy, [x.to(dev) for x in obs], bodies, share)
            )  # .to / .cpu return their input where it is already there: no copies on the CPU
            for i in bodies:
                buffer.obs[i][t] = obs[i]
                buffer.actions[i][t] = actions[i]
            buffer.logprobs[t] = torch.cat(logprobs)
            buffer.values[t] = torch.cat(values)
            t1 = time.perf_counter()

            rewards = np.zeros(len(tasks) * n)
            boot_s = 0.0
            stepped = stepper.step([a.numpy() for a in actions])
            for i, (_, r, term, trunc, final_obs, finished) in enumerate(stepped):
                cols = slice(i * n, (i + 1) * n)
                rewards[cols] = r
                buffer.terminated[t, cols] = torch.from_numpy(term)
                buffer.truncated[t, cols] = torch.from_numpy(trunc)
                times.episodes += finished
                times.episode_keys += [(t, i, j) for j in sorted(final_obs)]  # one episode per ended env, in env order
                # Truncated (time limit) episodes are bootstrapped with V(final obs); rare, so one small forward.
                boot = [j for j, o in final_obs.items() if trunc[j] and not term[j]]
                if boot:
                    t2 = time.perf_counter()
                    raw = torch.from_numpy(np.stack([final_obs[j] for j in boot]))
                    x = obs_norm.normalize(raw, morphs[i]) if obs_norm is not None else raw
                    v = policy([x.to(dev)], [i], with_value=True).value[0].cpu()
                    buffer.final_values[t, [i * n + j for j in boot]] = v
                    boot_s += time.perf_counter() - t2
            t3 = time.perf_counter()
            rewards_t = torch.from_numpy(rewards)
            done = buffer.terminated[t] | buffer.truncated[t]
            buffer.rewards[t] = reward_scaler(rewards_t, done) if reward_scaler is not None else rewards_t.float()
            times.policy_s += t1 - t0 + boot_s
            times.env_s += t3 - t1 - boot_s

        t0 = time.perf_counter()
        obs = normalize([torch.from_numpy(task.obs) for task in tasks], update=False)
        buffer.last_values[:] = torch.cat(policy([x.to(dev) for x in obs], bodies, with_value=True).value).cpu()
        times.policy_s += time.perf_counter() - t0
    return times
