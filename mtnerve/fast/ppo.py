"""Two pieces of the PPO update as one C++ call each: the loss after the policy's forward (with its
gradient), and global-norm gradient clipping with the Adam step.

A caller asks :func:`loss_supports` / :func:`clip_adam_supports` and runs :func:`ppo_loss` /
:func:`clip_adam_step`, or else its own reference (``mtnerve/ppo/ppo.py``: the loss in PyTorch ops,
``clip_grad_norm_`` and ``optimizer.step()``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from mtnerve.fast import build

PARTS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac")


# ---------------------------------------------------------------------- the PPO loss
def loss_supports(*tensors: Tensor | None) -> bool:
    """Whether :func:`ppo_loss` takes these inputs: every one present (a value of ``None``, an unseen
    body's, is for the reference), float32 CPU tensors and the C++ kernels in use."""
    return all(t is not None for t in tensors) and build.runs_on(*tensors)


def ppo_loss(
    means: Sequence[Tensor], log_stds: Sequence[Tensor], values: Sequence[Tensor], actions: Sequence[Tensor],
    old_logp: Tensor, advantages: Tensor, returns: Tensor, old_values: Tensor, group_w: Sequence[float],
    clip: float, vf_coef: float, ent_coef: float, clip_value: bool, norm_adv: bool,
) -> tuple[Tensor, dict[str, Tensor]]:  # fmt: skip
    """The clipped-surrogate PPO loss of one minibatch and its parts (``ppo_loss_forward`` /
    ``ppo_loss_backward`` in ``ppo.cpp``) from the groups' means ``(k_g, A_g)``, log stds ``(A_g,)``,
    values ``(k_g,)`` and actions ``(k_g, A_g)``, the samples' old log-probs, advantages, returns and old
    values ``(B,)`` in group order, and a sample weight per group. The caller has checked
    :func:`loss_supports`."""
    tensors = [*means, *log_stds, *values]
    cfg = (float(clip), float(vf_coef), float(ent_coef), bool(clip_value), bool(norm_adv))
    loss, *parts = _PPOLoss.apply(cfg, [float(w) for w in group_w], list(actions), old_logp, advantages, returns,
                                  old_values, len(means), *tensors)  # fmt: skip
    return loss, dict(zip(PARTS, parts))


class _PPOLoss(torch.autograd.Function):
    """:func:`ppo_loss`. Differentiable inputs: every group's mean, then log std, then value."""

    @staticmethod
    def forward(ctx, cfg, group_w, actions, old_logp, adv, returns, old_values, groups: int, *tensors: Tensor):
        means, log_stds, values = tensors[:groups], tensors[groups : 2 * groups], tensors[2 * groups :]
        clip, vf_coef, ent_coef, clip_value, norm_adv = cfg
        ext = ctx.ext = build.extension()  # the backward runs on the module the forward ran on
        out = ext.ppo_loss_forward(list(means), list(log_stds), list(values), actions, old_logp, adv, returns,
                                   old_values, group_w, clip, vf_coef, ent_coef, clip_value, norm_adv)  # fmt: skip
        ctx.save_for_backward(out[-1], *means, *log_stds)
        ctx.actions, ctx.group_w, ctx.ent_coef, ctx.groups = actions, group_w, ent_coef, groups
        ctx.mark_non_differentiable(*out[1:-1])
        return tuple(out[:-1])

    @staticmethod
    @once_differentiable
    def backward(ctx, grad, *_parts):
        saved, *rest = ctx.saved_tensors
        groups = ctx.groups
        means, log_stds = rest[:groups], rest[groups:]
        grads = ctx.ext.ppo_loss_backward(grad, list(means), list(log_stds), ctx.actions, saved, ctx.group_w,
                                          ctx.ent_coef)  # fmt: skip
        return (None,) * 8 + tuple(grads)


# ---------------------------------------------------------------------- gradient clipping and Adam
def _adam_state(optimizer: torch.optim.Optimizer) -> list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] | None:
    """``(param, grad, exp_avg, exp_avg_sq, step)`` of every parameter with a gradient, or None where
    :func:`clip_adam_step` does not implement this optimizer (see :func:`clip_adam_supports`)."""
    if not isinstance(optimizer, torch.optim.Adam) or len(optimizer.param_groups) != 1:
        return None
    group = optimizer.param_groups[0]
    if group["weight_decay"] or group["amsgrad"] or group["maximize"] or isinstance(group["lr"], Tensor):
        return None
    rows = []
    for p in group["params"]:
        if p.grad is None:
            continue
        state = optimizer.state.get(p)
        if not state:
            return None
        rows.append((p, p.grad, state["exp_avg"], state["exp_avg_sq"], state["step"]))
    return rows


def clip_adam_supports(optimizer: torch.optim.Optimizer) -> bool:
    """Whether :func:`clip_adam_step` implements this optimizer's next step: one Adam parameter group
    without weight decay, amsgrad, maximize or a tensor lr; its state already created (PyTorch's first
    step creates it); float32 CPU parameters, dense gradients and state; the C++ kernels in use."""
    rows = _adam_state(optimizer)
    if not rows or any(g.is_sparse for _, g, *_ in rows):
        return False
    return build.runs_on(*(t for row in rows for t in row))


def clip_adam_step(optimizer: torch.optim.Adam, max_norm: float) -> float:
    """``torch.nn.utils.clip_grad_norm_(params, max_norm)`` then ``optimizer.step()`` in one C++ call
    (``clip_adam_step`` in ``ppo.cpp``) on the optimizer's own state, which stays where PyTorch keeps
    it (checkpoints and resume see no difference). Returns the gradient norm before clipping; where it is
    not finite nothing changes. The caller has checked :func:`clip_adam_supports`."""
    rows = _adam_state(optimizer)
    if not rows:
        raise RuntimeError("fast.ppo.clip_adam_step: not this optimizer's step (ask fast.ppo.clip_adam_supports)")
    params, grads, avgs, sqs, steps = (list(x) for x in zip(*rows))
    group = optimizer.param_groups[0]
    beta1, beta2 = group["betas"]
    with torch.no_grad():
        return build.extension().clip_adam_step(params, grads, avgs, sqs, steps, float(max_norm), float(group["lr"]),
                                                float(beta1), float(beta2), float(group["eps"]))  # fmt: skip
