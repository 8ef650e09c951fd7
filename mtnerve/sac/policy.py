"""A SAC run's actors behind the :class:`~mtnerve.models.base.Policy` interface, so that evaluation,
``load_policy``, the sweeps and checkpoints treat a SAC run as they treat a PPO one.

Its means and log stds are those of the Gaussian *before* the tanh: :attr:`SACPolicy.squashed` tells the
reader (``LoadedPolicy.act``) to take ``tanh`` of the mean (or of a sample) and scale it to each
actuator's control range, as the SAC run acted.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from mtnerve.config import Config
from mtnerve.models import build_model
from mtnerve.models.base import Body, Policy, PolicyOutput
from mtnerve.morphology import Morphology
from mtnerve.sac.sac import MLPActor, clamp_log_std


class SACPolicy(Policy):
    """The actor of a SAC run: with ``model.kind: mlp`` one SAC actor (:class:`~mtnerve.sac.sac.MLPActor`,
    ``sac.hidden``) per training body; with a graph model (``log_std: state``) that one network for every
    body, any body it can drive included, its shared output network giving each joint its mean and its
    log std. No value: SAC's critics see actions too."""

    squashed = True

    def __init__(self, cfg: Config, morphologies: Sequence[Morphology]) -> None:
        super().__init__(morphologies)
        # DIAYN's skill-conditioned actor: the skill's one-hot (K columns) after each body's observation.
        self.skills = cfg.diayn.skills if cfg.algo == "diayn" else 0
        self.graph = cfg.model.kind != "mlp"
        if self.graph:  # a skill enters every node's initial state (NerveNet's ``conditions``)
            self.net = build_model(cfg.model, self.morphologies, conditions=self.skills)
            self.supports_unseen_bodies = self.net.supports_unseen_bodies
            self.per_task = tuple(f"net.{p}" for p in self.net.per_task)
        else:
            self.actors = nn.ModuleList(
                [MLPActor(m.obs_dim + self.skills, m.act_dim, tuple(cfg.sac.hidden)) for m in self.morphologies]
            )
            self.per_task = ("actors",)

    def forward(self, obs: Sequence[Tensor], bodies: Sequence[Body], with_value: bool = True) -> PolicyOutput:
        """obs[i] ``(k_i, O_i)`` → the pre-tanh mean ``(k_i, A_i)`` and the bounded log std ``(k_i, A_i)``
        (state-dependent, unlike the PPO models' ``(A_i,)``); ``value`` is None."""
        if self.graph:
            if self.skills:  # the skill's one-hot after each body's own columns
                cut = [o.shape[-1] - self.skills for o in obs]
                condition = [o[:, c:] for o, c in zip(obs, cut)]
                obs = [o[:, :c] for o, c in zip(obs, cut)]
                out = self.net(obs, bodies, with_value=False, condition=condition)
            else:
                out = self.net(obs, bodies, with_value=False)
            return PolicyOutput(mean=out.mean, log_std=[clamp_log_std(s) for s in out.log_std], value=None)
        means, log_stds = [], []
        for o, b in zip(obs, bodies, strict=True):
            task, m = self.resolve(b)
            if task is None:
                raise ValueError(f"a SAC MLP actor cannot drive a body it was not built for ({m.name!r})")
            if o.shape[-1] != m.obs_dim + self.skills:
                with_skill = f" (its {m.obs_dim} and the skill's {self.skills})" if self.skills else ""
                raise ValueError(f"observations of {m.name!r} must have {m.obs_dim + self.skills} columns{with_skill}, "
                                 f"got {tuple(o.shape)}")  # fmt: skip
            mean, log_std = self.actors[task](o)
            means.append(mean)
            log_stds.append(log_std)
        return PolicyOutput(mean=means, log_std=log_stds, value=None)


def squash_to_range(u: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """Pre-tanh actions ``(k, A)`` → actions in each actuator's ``[low, high]``: ``low + (tanh u + 1)(high − low)/2``."""
    return low + (torch.tanh(u) + 1.0) * 0.5 * (high - low)


__all__ = ["SACPolicy", "squash_to_range"]
