"""DIAYN's own parts (Eysenbach et al., "Diversity is All You Need", ICLR 2019); SAC does the rest.

A skill ``z ∈ {0 … K−1}`` is drawn uniformly, ``p(z) = 1/K``, for each episode and held through it; the
actor and the critics see its one-hot beside the observation. A discriminator ``q_φ(z | s′)`` learns to
tell the skill from the states it leads to, and SAC maximises, instead of the task's reward, ::

    r(s′, z) = log q_φ(z | s′) − log p(z) = log_softmax(q_φ(f(s′)))[z] + log K

computed when a minibatch is drawn, with the current discriminator, on ``f(s′)``: the discriminator's
view of the next state (the prior). The discriminator then takes a cross-entropy step on the same
minibatch. With the temperature α fixed (0.1, the paper's), the objective is ``I(S; Z) + α H(A | S)``
less ``I(A; Z | S)``: skills that are told apart by where they go, each as random as it can be.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from mtnerve.morphology import Morphology

XY = "xy"  # the prior of a free-floating body: its root's world x and y, read from qpos, not the observation


def prior_columns(morphology: Morphology, prior: str) -> list[int] | str | None:
    """What the discriminator reads under ``prior``: ``None`` for "obs" (every observation column), the
    columns of the torso's forward velocity and height (root features ``vel_x``, ``z``) for
    "xvel_height", and :data:`XY` for "xy" (a free root's x and y, which the observation leaves out)."""
    if prior == "obs":
        return None
    if prior == XY:
        if morphology.root_kind != "free":
            raise ValueError(f"prior 'xy' needs a free-floating root; {morphology.name!r}'s is {morphology.root_kind!r}"
                             " (a planar walker's prior is 'xvel_height')")  # fmt: skip
        return XY
    if prior != "xvel_height":
        raise ValueError(f"unknown discriminator prior {prior!r}; the priors are 'obs', 'xvel_height' and 'xy'")
    root = next(seg for seg in morphology.obs_layout if seg.node == 0)
    missing = [f for f in ("vel_x", "z") if f not in root.feature_names]
    if missing:
        raise ValueError(f"prior 'xvel_height' needs the root's {missing} in {morphology.name!r}'s observation")
    return [root.start + root.feature_names.index(f) for f in ("vel_x", "z")]


def skill_features(
    obs: np.ndarray, columns: Sequence[int] | str | None, root_xy: np.ndarray | None = None
) -> np.ndarray:
    """What the discriminator sees of states ``obs (n, O)`` (with ``root_xy (n, 2)`` under the x-y prior): ``(n, F)``."""
    if columns == XY:
        if root_xy is None:
            raise ValueError("the x-y prior reads the root's x and y: give root_xy")
        x = root_xy
    else:
        x = obs if columns is None else obs[:, list(columns)]
    return np.ascontiguousarray(x, dtype=np.float32)


def one_hot(z: np.ndarray, skills: int) -> np.ndarray:
    """Skill indices ``(n,)`` → their one-hots ``(n, K)``, float32."""
    out = np.zeros((len(z), skills), np.float32)
    out[np.arange(len(z)), np.asarray(z, dtype=np.int64)] = 1.0
    return out


def pseudo_reward(logits: Tensor, z: Tensor) -> Tensor:
    """DIAYN's reward ``log q(z | s′) − log p(z)`` with ``p`` uniform: ``logits (B, K)``, ``z (B,)`` long → ``(B,)``.

    It is ``log K`` (= −log p(z)) where the discriminator is sure of the right skill, 0 at chance, and
    negative where it takes the state for another skill's."""
    skills = logits.shape[-1]
    return torch.log_softmax(logits, dim=-1).gather(-1, z.unsqueeze(-1)).squeeze(-1) + math.log(skills)


class Discriminator(nn.Module):
    """``q_φ(z | s′)``: a ReLU MLP from the prior's features ``(B, F)`` to the skills' logits ``(B, K)``."""

    def __init__(self, features: int, skills: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for fan_in, fan_out in zip([features, *hidden[:-1]], hidden):
            layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
        layers.append(nn.Linear(hidden[-1] if hidden else features, skills))
        self.net = nn.Sequential(*layers)

    def forward(self, features: Tensor) -> Tensor:
        return self.net(features)


class SkillLearner:
    """The DIAYN side of a run over one body or several: each env's current skill, each body's
    discriminator (and one Adam over them all), and the per-skill distances of finished episodes.

    ``columns[i]``: the prior's observation columns of body ``i`` (:func:`prior_columns`). ``fixed``: a
    skill every episode takes (fine-tuning one skill on the task's reward): then nothing is drawn, the
    reward is left as the env's and the discriminators rest."""

    def __init__(self, skills: int, envs: Sequence[int], columns: Sequence[list[int] | None],
                 obs_dims: Sequence[int], hidden: Sequence[int], lr: float, seed: int,
                 fixed: int | None = None) -> None:  # fmt: skip
        from mtnerve.sac.sac import make_adam

        self.skills = skills
        self.fixed = fixed
        self.columns = list(columns)
        self.rng = np.random.default_rng([seed, 3])
        if fixed is None:
            self.z = [self.rng.integers(0, skills, n) for n in envs]  # each env's skill, held for its episode
        else:
            self.z = [np.full(n, fixed, dtype=np.int64) for n in envs]
        widths = [d if c is None else 2 if c == XY else len(c) for d, c in zip(obs_dims, self.columns)]
        self.discriminators = nn.ModuleList([Discriminator(w, skills, hidden) for w in widths])
        self.optimizer = make_adam(self.discriminators.parameters(), lr)
        self.distances: list[list[list[float]]] = [[[] for _ in range(skills)] for _ in envs]  # last 10 per skill

    def feature_widths(self) -> list[int]:
        return [d.net[0].in_features for d in self.discriminators]

    def condition(self, i: int, obs: np.ndarray) -> np.ndarray:
        """Body ``i``'s observations ``(n, O)`` with each env's skill one-hot beside them: ``(n, O + K)``."""
        return np.concatenate([obs, one_hot(self.z[i], self.skills)], axis=1)

    def extras(self, i: int, next_obs: np.ndarray, root_xy: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """What the buffer keeps of a transition for DIAYN: its skill and the prior's view of ``s′``."""
        feats = skill_features(next_obs, self.columns[i], root_xy)
        return {"skill": self.z[i][:, None].astype(np.float32), "next_feat": feats}

    def episodes_ended(self, i: int, envs: Sequence[int], distances: Sequence[float]) -> None:
        """Record the ended episodes' distances under their skills, then draw each of those envs a new skill."""
        for j, d in zip(envs, distances, strict=True):
            window = self.distances[i][int(self.z[i][j])]
            window.append(float(d))
            del window[:-10]
        if len(envs) and self.fixed is None:
            self.z[i][list(envs)] = self.rng.integers(0, self.skills, len(envs))

    def relabel_and_learn(self, batches: list[dict[str, Tensor]]) -> list[dict[str, float]]:
        """Put DIAYN's reward in every body's minibatch (the current discriminator's, no gradient), then
        take the discriminators' cross-entropy step on the same minibatches. Per body: mean log q(z|s′)
        and the discriminator's accuracy, both before its step."""
        losses, stats = [], []
        for disc, batch in zip(self.discriminators, batches, strict=True):
            z = batch["skill"].squeeze(-1).long()
            logits = disc(batch["next_feat"])
            batch["reward"] = pseudo_reward(logits.detach(), z)
            losses.append(nn.functional.cross_entropy(logits, z))
            log_q = torch.log_softmax(logits.detach(), -1).gather(-1, z.unsqueeze(-1)).mean()
            accuracy = (logits.detach().argmax(-1) == z).float().mean()
            stats.append({"log_q": float(log_q), "disc_accuracy": float(accuracy)})
        self.optimizer.zero_grad(set_to_none=True)
        (sum(losses) / len(losses)).backward()
        self.optimizer.step()
        return stats

    def distance_stats(self, i: int) -> dict[str, float]:
        """The spread of body ``i``'s skills: the least and the most of their mean distances per episode."""
        means = [sum(w) / len(w) for w in self.distances[i] if w]
        if not means:
            return {}
        return {"skill_distance_min": min(means), "skill_distance_max": max(means), "skills_seen": float(len(means))}

    def state_dict(self) -> dict:
        return {"discriminators": self.discriminators.state_dict(), "optimizer": self.optimizer.state_dict(),
                "rng": self.rng.bit_generator.state, "z": [torch.from_numpy(z.copy()) for z in self.z],
                "distances": self.distances}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        import copy

        self.discriminators.load_state_dict(state["discriminators"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.rng.bit_generator.state = state["rng"]
        self.z = [z.numpy().copy() for z in state["z"]]
        self.distances = [[list(w) for w in body] for body in state["distances"]]
