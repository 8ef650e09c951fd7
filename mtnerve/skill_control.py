"""A controller over a DIAYN run's skills (the paper's second use): on a sparse task, a small policy
picks one of the frozen skills every ``k`` control steps, trained by PPO over that discrete choice.

The task here is :class:`ReachX`: reach ``x = target`` metres from the start (``−4``: four metres
*backwards*, which the walker's own reward, paying forward velocity, never asks for) within the env's
time limit, rewarded 1 on arrival and 0 otherwise. SAC from scratch sees a reward only once a random
walk gets there, and a planar walker falls long before it drifts four metres backwards by chance; a
skill that already walks backwards gets there in one choice repeated.

    python tools/skill_controller.py train --checkpoint RUN --env mtnerve/Walker-Hopper-v0 --out DIR
    python tools/skill_controller.py eval --controller DIR --episodes 100       # success_rate=...

:class:`SkillControlEnv` is the controller's environment: ``Discrete(K)`` actions, each running the
chosen skill (deterministic actions of the frozen DIAYN policy) for ``k`` control steps, the
observation the walker's own plus its torso's x from the start. :func:`train_controller` is a plain
discrete PPO (CleanRL's recipe: GAE, the clipped surrogate, an entropy bonus, several epochs of
minibatches); the controller is a 64-64 tanh MLP with a categorical head and a value head.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from mtnerve.files import atomic_write_bytes
from mtnerve.inference import LoadedPolicy, load_policy


class ReachX(gym.Wrapper):
    """The sparse task: reward 1 (and the episode ends) on the first step at which the torso has moved
    ``target`` metres along x from where the episode started (beyond it, in ``target``'s direction); 0
    at every other step. The walker's own fall rule and time limit still end an episode, rewarded 0."""

    def __init__(self, env: gym.Env, target: float) -> None:
        super().__init__(env)
        if target == 0:
            raise ValueError("ReachX: a target of 0 m is reached before the first step")
        self.target = float(target)
        self.start = 0.0

    def travelled(self) -> float:
        return self.env.unwrapped.torso_x() - self.start

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.start = self.env.unwrapped.torso_x()
        return obs, info

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        x = self.travelled()
        reached = x <= self.target if self.target < 0 else x >= self.target
        info = {**info, "reached": bool(reached), "travelled": x}
        return obs, float(reached), bool(terminated or reached), truncated, info


class SkillControlEnv(gym.Env):
    """``Discrete(K)``: action ``z`` runs skill ``z`` of ``policy`` for ``k`` control steps of ``env`` (a
    :class:`ReachX`-wrapped walker), or until the episode ends. The observation is the walker's
    observation and the torso's x from the start; the reward the task's, summed over the ``k`` steps."""

    def __init__(self, policy: LoadedPolicy, env: ReachX, k: int) -> None:
        if not policy.skills:
            raise ValueError("a controller over skills needs a skill-conditioned (DIAYN) policy")
        if k < 1:
            raise ValueError(f"k, the control steps per choice, must be at least 1, got {k}")
        self.policy, self.env, self.k = policy, env, k
        self.morphology = env.unwrapped.morphology
        self.action_space = gym.spaces.Discrete(policy.skills)
        n = self.morphology.obs_dim + 1
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)
        self.obs: np.ndarray | None = None

    def _observe(self) -> np.ndarray:
        return np.append(self.obs, self.env.travelled()).astype(np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        self.obs, info = self.env.reset(seed=seed)
        return self._observe(), info

    def step(self, action: int):
        low, high = self.env.action_space.low, self.env.action_space.high
        total, terminated, truncated, info = 0.0, False, False, {}
        for _ in range(self.k):
            a = self.policy.act(self.obs, self.morphology, True, low=low, high=high, skill=int(action))
            self.obs, r, terminated, truncated, info = self.env.step(a)
            total += r
            if terminated or truncated:
                break
        return self._observe(), total, terminated, truncated, info


# ---------------------------------------------------------------------- the controller and its PPO
class Controller(nn.Module):
    """A categorical policy over K skills and a value, both 64-64 tanh MLPs of the observation."""

    def __init__(self, obs_dim: int, skills: int, hidden: int = 64) -> None:
        super().__init__()

        def net(out: int, gain: float) -> nn.Sequential:
            layers = [
                nn.Linear(obs_dim, hidden),
                nn.Tanh(),
                nn.Linear(hidden, hidden),
                nn.Tanh(),
                nn.Linear(hidden, out),
            ]
            for layer in layers[::2]:
                nn.init.orthogonal_(layer.weight, math.sqrt(2))
                nn.init.zeros_(layer.bias)
            nn.init.orthogonal_(layers[-1].weight, gain)
            return nn.Sequential(*layers)

        self.pi, self.v = net(skills, 0.01), net(1, 1.0)

    def forward(self, obs: Tensor) -> tuple[torch.distributions.Categorical, Tensor]:
        """obs ``(B, O)`` → the skills' distribution over ``B`` rows and values ``(B,)``."""
        return torch.distributions.Categorical(logits=self.pi(obs)), self.v(obs).squeeze(-1)


@dataclass
class ControllerSettings:
    decisions: int = 20_000  # controller steps (choices) in all
    envs: int = 4
    rollout: int = 128  # choices per env between updates
    epochs: int = 4
    minibatch: int = 128
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.01
    seed: int = 0


def train_controller(make_env: Callable[[], SkillControlEnv], s: ControllerSettings,
                     log: Callable[[dict], None] | None = None) -> Controller:  # fmt: skip
    """PPO over the skills: ``s.envs`` controller envs, ``s.rollout`` choices each per update."""
    torch.manual_seed(s.seed)
    envs = [make_env() for _ in range(s.envs)]
    obs = np.stack([e.reset(seed=s.seed + j)[0] for j, e in enumerate(envs)])
    net = Controller(obs.shape[1], envs[0].action_space.n)
    opt = torch.optim.Adam(net.parameters(), lr=s.lr, eps=1e-5)
    episode_return = np.zeros(s.envs)
    finished: list[float] = []
    done_decisions = 0
    while done_decisions < s.decisions:
        b_obs, b_act, b_logp, b_val, b_rew, b_done = [], [], [], [], [], []
        for _ in range(s.rollout):
            with torch.no_grad():
                dist, value = net(torch.from_numpy(obs))
                action = dist.sample()
            b_obs.append(obs)
            b_act.append(action)
            b_logp.append(dist.log_prob(action))
            b_val.append(value)
            rewards, dones, nxt = np.zeros(s.envs), np.zeros(s.envs), []
            for j, e in enumerate(envs):
                o, r, term, trunc, _ = e.step(int(action[j]))
                rewards[j], episode_return[j] = r, episode_return[j] + r
                dones[j] = float(term)  # a cut by the time limit bootstraps; only a real end does not
                if term or trunc:
                    finished.append(episode_return[j])
                    episode_return[j] = 0.0
                    o, _ = e.reset()
                nxt.append(o)
            b_rew.append(torch.from_numpy(rewards).float())
            b_done.append(torch.from_numpy(dones).float())
            obs = np.stack(nxt)
        done_decisions += s.rollout * s.envs
        with torch.no_grad():
            last = net(torch.from_numpy(obs))[1]
        values = torch.stack(b_val)
        adv = torch.zeros_like(values)
        gae = torch.zeros(s.envs)
        for t in reversed(range(s.rollout)):
            nxt_value = last if t == s.rollout - 1 else values[t + 1]
            delta = b_rew[t] + s.gamma * nxt_value * (1 - b_done[t]) - values[t]
            gae = delta + s.gamma * s.gae_lambda * (1 - b_done[t]) * gae
            adv[t] = gae
        returns = (adv + values).reshape(-1)
        flat = (torch.from_numpy(np.concatenate(b_obs)), torch.cat(b_act), torch.cat(b_logp), adv.reshape(-1), returns)
        n = flat[0].shape[0]
        for _ in range(s.epochs):
            for idx in torch.randperm(n).split(s.minibatch):
                o, a, logp, ad, ret = (x[idx] for x in flat)
                dist, v = net(o)
                ratio = (dist.log_prob(a) - logp).exp()
                ad = (ad - ad.mean()) / (ad.std() + 1e-8) if len(idx) > 1 else ad
                pg = torch.max(-ad * ratio, -ad * ratio.clamp(1 - s.clip, 1 + s.clip)).mean()
                loss = pg + 0.5 * (v - ret).pow(2).mean() - s.ent_coef * dist.entropy().mean()
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), 0.5)
                opt.step()
        if log is not None:
            recent = finished[-20:]
            log({"decisions": done_decisions, "success": float(np.mean(recent)) if recent else None})
    return net


def success_rate(act: Callable[[np.ndarray], int | np.ndarray], env: gym.Env, episodes: int, seed: int = 0) -> float:
    """The share of ``episodes`` (resets ``seed, seed + 1, …``) in which ``act`` reaches the task."""
    hits = 0
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        while True:
            obs, _, terminated, truncated, info = env.step(act(obs))
            if terminated or truncated:
                hits += bool(info.get("reached", False))
                break
    return hits / episodes


# ---------------------------------------------------------------------- files
def save_controller(net: Controller, out: Path, meta: dict) -> None:
    """``controller.pt`` (plain tensors) and ``controller.json`` (what it controls: run, env, task, k)."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "controller.pt", lambda f: torch.save(net.state_dict(), f))
    atomic_write_bytes(out / "controller.json", lambda f: f.write(json.dumps(meta, indent=1).encode()))


def load_controller(out: Path) -> tuple[Controller, dict, SkillControlEnv]:
    """The controller, its description and a fresh env of its task (loads the DIAYN run it controls)."""
    meta = json.loads((out / "controller.json").read_text())
    env = make_control_env(meta["checkpoint"], meta["env"], meta["target"], meta["k"])
    net = Controller(env.observation_space.shape[0], env.action_space.n)
    net.load_state_dict(torch.load(out / "controller.pt", map_location="cpu", weights_only=True))
    return net.eval(), meta, env


def make_control_env(checkpoint: str | Path, env_id: str, target: float, k: int) -> SkillControlEnv:
    from mtnerve.evaluate import make_eval_env

    policy = load_policy(checkpoint)
    return SkillControlEnv(policy, ReachX(make_eval_env(policy, env_id), target), k)


__all__ = ["Controller", "ControllerSettings", "ReachX", "SkillControlEnv", "load_controller", "make_control_env",
           "save_controller", "success_rate", "train_controller"]  # fmt: skip
