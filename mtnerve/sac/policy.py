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


__all__ = ["GraphTwinQ", "SACPolicy", "squash_to_range"]


class GraphTwinQ(nn.Module):
    """Twin Q critics as graph networks over every body (``sac.critic: graph``): each is the actor's kind
    of graph model, with each joint's action an input of its node (a learned linear map of the action
    added to the joint's initial state) and a pooled readout (the mean of every node type's final states,
    through the value MLP) as its Q. Under DIAYN the skill enters every node as the actor's does.

    The interface :class:`~mtnerve.sac.sac.SAC` calls: ``(obs list, action list) → [(2, B_i)]``."""

    def __init__(self, cfg: Config, morphologies: Sequence[Morphology], skills: int = 0) -> None:
        super().__init__()
        import dataclasses

        critic = dataclasses.replace(cfg.model, value="shared", value_readout="pool", log_std="shared")
        self.skills = skills
        self.nets = nn.ModuleList([build_model(critic, morphologies, conditions=skills) for _ in range(2)])
        self.action_in = nn.ModuleList([nn.Linear(1, cfg.model.hidden) for _ in range(2)])

    def forward(self, obs: Sequence[Tensor], action: Sequence[Tensor]) -> list[Tensor]:
        bodies = list(range(len(obs)))
        condition = None
        if self.skills:  # the skill's one-hot after each body's own columns
            condition = [o[:, o.shape[-1] - self.skills :] for o in obs]
            obs = [o[:, : o.shape[-1] - self.skills] for o in obs]
        flat_actions = torch.cat([a.reshape(-1) for a in action])
        qs = []
        for net, action_in in zip(self.nets, self.action_in):
            resolved = [net.resolve(b) for b in bodies]
            gmorphs = [net._graph_morphology(m) for _, m in resolved]
            gb = net.cache.get([(g, o.shape[0]) for g, o in zip(gmorphs, obs)], obs[0].device)
            x = gb.node_features(obs)
            # each actuator's action on its joint's row (the inverse of GraphBatch.split_actions)
            joint = torch.zeros(x["joint"].shape[0], dtype=flat_actions.dtype, device=flat_actions.device)
            joint = joint.index_copy(0, gb.action_index, flat_actions)
            offsets = {"joint": action_in(joint.unsqueeze(-1))}
            for t, code in (net._offsets(gb, condition) or {}).items():
                offsets[t] = offsets[t] + code if t in offsets else code
            qs.append(net._forward_graph(gb, x, obs, resolved, True, offsets).value)
        return [torch.stack([q1, q2]) for q1, q2 in zip(*qs, strict=True)]
