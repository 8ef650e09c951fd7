"""The MLP baselines of the NerveNet paper, behind the same :class:`Policy` interface.

- ``mlp``: one tanh MLP per body for the policy and another for the value, a log std vector per body.
- ``mlp_sharing``: per-body input and output layers around hidden layers shared by every body.
- ``mlp_aggregation``: body ``b``'s observation element ``i`` is multiplied by its own learned
  ``1×h₁`` vector and the products are summed (i.e. a per-body ``(obs_dim, h₁)`` matrix, no bias),
  giving a first hidden layer of fixed size; a shared bias, shared layers above, per-body output.

None of them can drive a body they were not built for: their input layers are per body.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from mtnerve.models.base import Body, Policy, PolicyOutput
from mtnerve.models.config import ModelConfig
from mtnerve.models.layers import HIDDEN_GAIN, POLICY_GAIN, VALUE_GAIN, mlp, ortho_linear
from mtnerve.morphology import Morphology


class _MLPPolicy(Policy):
    """Shared plumbing: task lookup with a clear error for unseen bodies, per-task log std."""

    supports_unseen_bodies = False
    kind = "mlp"
    per_task = ("pi", "vf", "log_std")
    value_modules = ("vf",)

    def __init__(self, cfg: ModelConfig, morphologies: Sequence[Morphology]) -> None:
        super().__init__(morphologies)
        if not self.morphologies:
            raise ValueError(f"model kind {self.kind!r} needs at least one training body")
        if not cfg.mlp_layers:
            raise ValueError(f"model kind {self.kind!r} needs at least one hidden layer (ModelConfig.mlp_layers)")
        self.cfg = cfg
        self.log_std = nn.ParameterList(
            [nn.Parameter(torch.full((m.act_dim,), float(cfg.init_log_std))) for m in self.morphologies]
        )

    def _tasks(self, obs: Sequence[Tensor], bodies: Sequence[Body]) -> list[int]:
        tasks = []
        for o, b in zip(obs, bodies):
            task, m = self.resolve(b)
            if task is None:
                raise ValueError(
                    f"model kind {self.kind!r} cannot drive a body it was not built for ({m.name!r}); "
                    "use nervenet, treenet or transformer"
                )
            if o.shape[-1] != m.obs_dim:
                raise ValueError(f"observations of {m.name!r} must have {m.obs_dim} columns, got {tuple(o.shape)}")
            tasks.append(task)
        return tasks

    def forward(self, obs: Sequence[Tensor], bodies: Sequence[Body], with_value: bool = True) -> PolicyOutput:
        """obs[i] ``(k_i, obs_dim_i)`` → mean ``(k_i, A_i)``, log std ``(A_i,)``, value ``(k_i,)``."""
        tasks = self._tasks(obs, bodies)
        mean = self._trunk(obs, tasks, "pi")
        value = [v.squeeze(-1) for v in self._trunk(obs, tasks, "vf")] if with_value else None
        return PolicyOutput(mean=mean, log_std=[self.log_std[t] for t in tasks], value=value)

    def _trunk(self, obs: Sequence[Tensor], tasks: list[int], head: str) -> list[Tensor]:
        raise NotImplementedError


class MLPPolicy(_MLPPolicy):
    """One ``mlp_layers`` tanh MLP per body for the policy, another for the value."""

    kind = "mlp"

    def __init__(self, cfg: ModelConfig, morphologies: Sequence[Morphology]) -> None:
        super().__init__(cfg, morphologies)
        self.pi = nn.ModuleList([mlp(m.obs_dim, cfg.mlp_layers, m.act_dim, out_gain=POLICY_GAIN) for m in morphologies])
        self.vf = nn.ModuleList([mlp(m.obs_dim, cfg.mlp_layers, 1, out_gain=VALUE_GAIN) for m in morphologies])

    def _trunk(self, obs, tasks, head):
        nets = self.pi if head == "pi" else self.vf
        return [nets[t](o) for o, t in zip(obs, tasks)]


class _SharedHidden(nn.Module):
    """Per-body first layer → shared hidden layers → per-body output layer, for one head."""

    def __init__(
        self, first: nn.ModuleList, first_bias: nn.Parameter | None, widths: list[int], outs: list[int], gain: float
    ):
        super().__init__()
        self.first = first
        self.first_bias = first_bias
        self.hidden = (
            mlp(widths[0], widths[1:-1], widths[-1], out_activation=True) if len(widths) > 1 else nn.Identity()
        )
        self.out = nn.ModuleList([ortho_linear(widths[-1], a, gain) for a in outs])

    def forward(self, obs: Sequence[Tensor], tasks: list[int]) -> list[Tensor]:
        """Shared layers run once over the concatenated groups: ``(Σ k_i, h)``."""
        z = [self.first[t](o) for o, t in zip(obs, tasks)]
        z = z[0] if len(z) == 1 else torch.cat(z)
        if self.first_bias is not None:
            z = z + self.first_bias
        z = self.hidden(torch.tanh(z))
        return [self.out[t](p) for p, t in zip(z.split([o.shape[0] for o in obs]), tasks)]


class MLPSharing(_MLPPolicy):
    """Per-body input layer (``obs_dim → h₁``) and output layer, shared hidden layers."""

    kind = "mlp_sharing"
    per_task = ("pi.first", "pi.out", "vf.first", "vf.out", "log_std")

    def __init__(self, cfg: ModelConfig, morphologies: Sequence[Morphology]) -> None:
        super().__init__(cfg, morphologies)
        widths = list(cfg.mlp_layers)

        def head(outs: list[int], gain: float) -> _SharedHidden:
            first = nn.ModuleList([ortho_linear(m.obs_dim, widths[0]) for m in morphologies])
            return _SharedHidden(first, None, widths, outs, gain)

        self.pi = head([m.act_dim for m in morphologies], POLICY_GAIN)
        self.vf = head([1] * len(morphologies), VALUE_GAIN)

    def _trunk(self, obs, tasks, head):
        return (self.pi if head == "pi" else self.vf)(obs, tasks)


class MLPAggregation(_MLPPolicy):
    """Per-element ``1×h₁`` vectors summed into a fixed-size first layer (per-body ``(obs_dim, h₁)``
    matrix without bias, one shared bias), shared layers above, per-body output layer."""

    kind = "mlp_aggregation"
    per_task = ("pi.first", "pi.out", "vf.first", "vf.out", "log_std")

    def __init__(self, cfg: ModelConfig, morphologies: Sequence[Morphology]) -> None:
        super().__init__(cfg, morphologies)
        widths = list(cfg.mlp_layers)

        def head(outs: list[int], gain: float) -> _SharedHidden:
            first = nn.ModuleList([ortho_linear(m.obs_dim, widths[0], HIDDEN_GAIN, bias=False) for m in morphologies])
            return _SharedHidden(first, nn.Parameter(torch.zeros(widths[0])), widths, outs, gain)

        self.pi = head([m.act_dim for m in morphologies], POLICY_GAIN)
        self.vf = head([1] * len(morphologies), VALUE_GAIN)

    def _trunk(self, obs, tasks, head):
        return (self.pi if head == "pi" else self.vf)(obs, tasks)
