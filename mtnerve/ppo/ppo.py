"""The PPO update of one shared policy over many bodies (Schulman et al. 2017; NerveNet's multi-task rule).

Per minibatch (samples drawn from every body and every time step of the rollout; the same number
of samples of every body when the bodies have equal sample counts, see :func:`minibatch_indices`)::

    Â      = (A − mean A) / (std A + 1e-8)                     advantages normalised over the minibatch
    ρ      = exp(log π(a|s) − log π_old(a|s))
    L_pg   = mean max(−Â ρ, −Â clip(ρ, 1 ± ε))                 clipped surrogate
    L_v    = ½ mean (V − R)²   (or ½ mean max((V − R)², (V_old + clip(V − V_old, ±ε) − R)²))
    L      = L_pg + c_v L_v − c_e H

Each mean is taken per body and the bodies' means are averaged with equal weight
(``task_weighting="task"``, the same as averaging per-task gradients as NerveNet does), or taken
over all samples (``"sample"``). Gradients are clipped by global norm; Adam with eps 1e-5. The
ranks of a data-parallel run compute this update together, each on its share of every minibatch
(:mod:`mtnerve.ppo.data_parallel`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from mtnerve import fast
from mtnerve.config import PPOConfig
from mtnerve.distributed import SINGLE, Comm
from mtnerve.models.base import Policy, gaussian_entropy, gaussian_log_prob
from mtnerve.ppo.buffer import TaskBatch
from mtnerve.ppo.data_parallel import PART_NAMES, Shard, all_reduce_gradients, loss_config


class NonFiniteError(RuntimeError):
    """A loss, gradient or parameter became NaN/inf; the update stops before touching the weights."""


@dataclass
class Minibatch:
    """One minibatch as groups: ``tasks[g]`` is the task of group ``g``, the other lists hold its rows."""

    tasks: list[int]
    obs: list[Tensor]
    actions: list[Tensor]
    logprobs: list[Tensor]
    values: list[Tensor]
    advantages: list[Tensor]
    returns: list[Tensor]


def minibatch_indices(sizes: list[int], minibatch_size: int, generator: torch.Generator | None = None) -> list[Tensor]:
    """One epoch's minibatches as indices into the concatenation of the tasks' samples; every sample once.

    Stratified when every task has the same number of samples ``N`` and ``minibatch_size`` is a
    multiple of the number of tasks ``T``: each minibatch holds ``k = minibatch_size / T`` samples of
    every task (a random partition of each task's samples; the last minibatch of an epoch takes the
    remainder, again the same count per task). That is NerveNet's estimator — per task a gradient on
    a minibatch of ``k``, averaged (``task_weighting="task"``) — and every minibatch has the same
    group sizes, hence the same cached graph structure. Otherwise a random mix of all samples.
    Drawn from ``generator`` (by default torch's global one)."""
    T, total = len(sizes), sum(sizes)
    if T > 1 and len(set(sizes)) == 1 and minibatch_size % T == 0:
        n, k = sizes[0], minibatch_size // T
        perms = torch.stack([torch.randperm(n, generator=generator) + i * n for i in range(T)])  # (T, n)
        return [perms[:, s : s + k].reshape(-1) for s in range(0, n, k)]
    perm = torch.randperm(total, generator=generator)
    return list(perm.split(minibatch_size))


def make_minibatch(batches: list[TaskBatch], idx: Tensor, offsets: Tensor) -> Minibatch:
    """Gather the rows ``idx`` (indices into the concatenation of all tasks' samples) grouped by task.
    The indices are worked out where ``idx`` is (the CPU generator's draws) and go to the samples'
    device once per group (on the CPU: no copy)."""
    task_of = torch.searchsorted(offsets[1:], idx, right=True)
    mb = Minibatch([], [], [], [], [], [], [])
    for i, b in enumerate(batches):
        local = idx[task_of == i] - offsets[i]
        if local.numel() == 0:
            continue
        local = local.to(b.obs.device)
        mb.tasks.append(i)
        mb.obs.append(b.obs[local])
        mb.actions.append(b.actions[local])
        mb.logprobs.append(b.logprobs[local])
        mb.values.append(b.values[local])
        mb.advantages.append(b.advantages[local])
        mb.returns.append(b.returns[local])
    return mb


def group_weights(sizes: list[int], weighting: str) -> list[float]:
    """The sample weight of each group of a minibatch of groups of ``sizes`` samples: ``1 / (G k_g)``
    (``"task"``: every body's mean counts equally) or ``1 / B`` (``"sample"``)."""
    if weighting == "task":
        return [1.0 / (len(sizes) * k) for k in sizes]
    return [1.0 / sum(sizes)] * len(sizes)


def ppo_loss(
    policy: Policy, mb: Minibatch, cfg: PPOConfig, fused: bool = True, weights: list[float] | None = None
) -> tuple[Tensor, dict[str, Tensor]]:
    """The total loss of one minibatch and its parts (detached), per the module docstring.
    ``weights``: the per-group sample weights, by default :func:`group_weights` of the minibatch's
    groups (a data-parallel rank passes those of the global minibatch, its loss a share of that one's).

    In PyTorch ops (the reference): only the log densities are computed group by group (the bodies
    have different action sizes); everything after runs once on the minibatch's concatenated samples,
    each part a weighted sum with per-sample weights ``1 / (groups · k_g)`` (``task_weighting="task"``)
    or ``1 / B`` (``"sample"``). Where the fast backend takes the inputs (and ``fused``), the same
    function after the policy's forward is one C++ call each way (:func:`mtnerve.fast.ppo.ppo_loss`;
    in PyTorch ops it is about 220 small ops and 70 autograd nodes per minibatch, a fixed cost;
    ``tests/test_ppo.py`` holds the two equal)."""
    out = policy(mb.obs, mb.tasks, with_value=True)
    sizes = [a.numel() for a in mb.advantages]
    if weights is None:
        weights = group_weights(sizes, cfg.task_weighting)
    old_logp, advantages, returns, old_values = (
        torch.cat(x) for x in (mb.logprobs, mb.advantages, mb.returns, mb.values)
    )
    per_sample = (old_logp, advantages, returns, old_values)
    if fused and fast.ppo.loss_supports(*out.mean, *out.log_std, *out.value, *mb.actions, *per_sample):
        return fast.ppo.ppo_loss(out.mean, out.log_std, out.value, mb.actions, *per_sample, weights, cfg.clip_coef,
                                 cfg.vf_coef, cfg.ent_coef, cfg.clip_value_loss, cfg.norm_adv)  # fmt: skip
    adv = advantages
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    newlogp = torch.cat([gaussian_log_prob(m, s, a) for m, s, a in zip(out.mean, out.log_std, mb.actions)])
    group_w = torch.tensor(weights, device=adv.device)
    counts = torch.tensor(sizes, device=adv.device)
    # (B,): the per-sample weight of every mean (the output size given: no device-to-host read of counts)
    w = group_w.repeat_interleave(counts, output_size=adv.numel())

    logratio = newlogp - old_logp
    ratio = logratio.exp()
    pg_loss = torch.dot(w, torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)))
    v = torch.cat(out.value)
    if cfg.clip_value_loss:
        v_clipped = old_values + (v - old_values).clamp(-cfg.clip_coef, cfg.clip_coef)
        v_loss = torch.dot(w, 0.5 * torch.max((v - returns).pow(2), (v_clipped - returns).pow(2)))
    else:
        v_loss = torch.dot(w, 0.5 * (v - returns).pow(2))
    # Entropy is state-independent: one value per group, weighted by the group's total weight.
    entropy = torch.dot(group_w * counts.to(group_w.dtype), torch.stack([gaussian_entropy(s) for s in out.log_std]))
    loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
    with torch.no_grad():
        parts = {
            "policy_loss": pg_loss.detach(),
            "value_loss": v_loss.detach(),
            "entropy": entropy.detach(),
            "approx_kl": ((ratio - 1) - logratio).mean(),
            "clipfrac": ((ratio - 1).abs() > cfg.clip_coef).float().mean(),
        }
    return loss, parts


def explained_variance(values: Tensor, returns: Tensor) -> float:
    """1 − Var[R − V] / Var[R]; NaN when the returns are constant."""
    var = returns.var()
    return float("nan") if var == 0 else float(1 - (returns - values).var() / var)


def make_adam(params, lr: float, eps: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel where it exists (one pass over all parameters): the same
    update as the per-parameter loop, which took 2.9 ms against 0.4 ms per step for NerveNet's 51
    parameter tensors on the 2-core dev CPU (about 5% of a PPO minibatch). Falls back to the loop
    for parameters the fused kernel does not take."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, eps=eps)


class PPOUpdater:
    """Owns the optimiser and the learning-rate schedule of one run."""

    def __init__(self, policy: Policy, cfg: PPOConfig, comm: Comm = SINGLE, envs: int = 0) -> None:
        """``comm``, ``envs``: a data-parallel run's ranks, and this rank's envs per task (its rollout's
        columns); every rank then computes the update of one process holding all the envs
        (:mod:`mtnerve.ppo.data_parallel`)."""
        self.policy, self.cfg = policy, cfg
        self.comm, self.envs = comm, envs
        # The parameters, listed once: walking the module tree for them took about 0.3 ms per minibatch.
        self.named_params = list(policy.named_parameters())
        self.params = [p for _, p in self.named_params]
        # What a value-only update (a value warm-up) holds still: everything the actions depend on.
        is_value = getattr(policy, "is_value_parameter", lambda name: False)  # a bare module: no value part
        self.policy_params = [p for n, p in self.named_params if not is_value(n)]
        self.has_value_params = len(self.policy_params) < len(self.params)
        self.optimizer = make_adam(self.params, cfg.lr, cfg.adam_eps)
        self.lr = cfg.lr  # the current base lr (changed by the schedule)
        self.fused_step = True  # clipping + Adam in one C++ call where it applies (False: PyTorch's)
        self.fused_loss = True  # the loss in one C++ call where it applies (False: PyTorch ops)

    # ------------------------------------------------------------------ learning rate
    def start_iteration(self, progress: float) -> float:
        """Set the lr for an iteration starting at ``progress`` = steps done / total steps ∈ [0, 1)."""
        if self.cfg.lr_schedule == "linear":
            self.lr = self.cfg.lr * (1.0 - progress)
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        return self.lr

    def _adapt_lr(self, kl: float) -> None:
        if self.cfg.lr_schedule != "kl_adaptive":
            return
        if kl > 2.0 * self.cfg.target_kl:
            self.lr = max(self.cfg.lr_min, self.lr / 1.5)
        elif kl < 0.5 * self.cfg.target_kl:
            self.lr = min(self.cfg.lr_max, self.lr * 1.5)

    # ------------------------------------------------------------------ update
    def update(self, batches: list[TaskBatch], value_only: bool = False) -> dict[str, float]:
        """One iteration's epochs of minibatch steps on ``batches`` (per task ``(N_i, ...)``; a rank's
        own samples in a data-parallel run); the mean loss parts, explained variance, last gradient norm.
        ``value_only``: step only the value function's parameters (the model's ``value_modules``; the
        others' gradients are dropped before clipping, so Adam leaves them and their state untouched):
        the action distribution after the update is exactly the one before it."""
        cfg = self.cfg
        if value_only and not self.has_value_params:
            raise ValueError(f"{type(self.policy).__name__} has no value-only parameters to train in a value warm-up")
        shard = Shard(self.comm, batches, self.envs) if self.comm.world > 1 else None
        generator = shard.generator() if shard is not None else None
        sizes = torch.tensor(shard.global_sizes if shard is not None else [b.obs.shape[0] for b in batches])
        offsets = torch.cat([torch.zeros(1, dtype=torch.long), sizes.cumsum(0)])
        sums: dict[str, float] = {}
        steps = 0
        grad_norm = 0.0
        epochs_run = 0
        for _ in range(cfg.epochs):
            epochs_run += 1
            epoch_kl, epoch_mbs = 0.0, 0
            for idx in minibatch_indices(sizes.tolist(), cfg.minibatch_size, generator):
                if shard is None:
                    parts = self._minibatch_gradient(make_minibatch(batches, idx, offsets))
                else:
                    parts = self._shard_gradient(batches, shard, idx)
                if value_only:
                    for p in self.policy_params:
                        p.grad = None
                grad_norm = self._clip_and_step()
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                steps += 1
                epoch_kl += float(parts["approx_kl"])
                epoch_mbs += 1
            if cfg.kl_early_stop and epoch_kl / epoch_mbs > 1.5 * cfg.target_kl:
                break
        for name, p in self.named_params:
            if not torch.isfinite(p).all():
                raise NonFiniteError(f"parameter {name} is no longer finite after the update")

        if shard is not None:
            shard.finish(generator)
        stats = {k: v / steps for k, v in sums.items()}
        if not value_only:  # a warm-up's KL is 0 by construction: it says nothing about the step size
            self._adapt_lr(stats["approx_kl"])
        values = torch.cat([b.values for b in batches]) if shard is None else shard.values
        returns = torch.cat([b.returns for b in batches]) if shard is None else shard.returns
        stats["explained_variance"] = explained_variance(values, returns)
        stats["grad_norm"] = float(grad_norm)
        stats["epochs"] = epochs_run
        stats["lr"] = self.optimizer.param_groups[0]["lr"]
        return stats

    def _minibatch_gradient(self, mb: Minibatch) -> dict[str, Tensor]:
        """The loss's gradient on ``mb`` into the parameters' ``.grad``; the loss parts. A non-finite
        loss raises :class:`NonFiniteError` before the weights change."""
        loss, parts = ppo_loss(self.policy, mb, self.cfg, fused=self.fused_loss)
        if not torch.isfinite(loss):
            raise NonFiniteError(
                f"PPO loss is {loss.item()} (policy {parts['policy_loss'].item()}, value {parts['value_loss'].item()}); "
                "stopping before the weights change"
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        return parts

    def _shard_gradient(self, batches: list[TaskBatch], shard: Shard, idx: Tensor) -> dict[str, float]:
        """A data-parallel rank's :meth:`_minibatch_gradient`: its share of global minibatch ``idx``,
        the gradients and parts summed over the ranks (the same on every rank afterwards, so every
        rank stops together on a non-finite loss)."""
        local = shard.local_rows(idx, self.cfg)
        self.optimizer.zero_grad(set_to_none=True)
        if local.tasks:
            weight_of = dict(
                zip(local.group_sizes, group_weights(list(local.group_sizes.values()), self.cfg.task_weighting))
            )
            mb = Minibatch(local.tasks, [], [], [], [], local.advantages, [])
            for i, rows in zip(local.tasks, local.rows):
                b = batches[i]
                rows = rows.to(b.obs.device)  # once per group (on the CPU: no copy)
                mb.obs.append(b.obs[rows]), mb.actions.append(b.actions[rows]), mb.logprobs.append(b.logprobs[rows])
                mb.values.append(b.values[rows]), mb.returns.append(b.returns[rows])
            weights = [weight_of[i] for i in local.tasks]
            loss, parts = ppo_loss(self.policy, mb, loss_config(self.cfg), fused=self.fused_loss, weights=weights)
            loss.backward()
        else:  # a rank may hold none of a small minibatch's samples: it adds zeros
            loss, parts = torch.zeros(()), {k: torch.zeros(()) for k in PART_NAMES}
        total, parts = all_reduce_gradients(self.params, self.comm, loss, parts, local.samples / local.total)
        if not math.isfinite(total):
            raise NonFiniteError(
                f"PPO loss is {total} (policy {parts['policy_loss']}, value {parts['value_loss']}); stopping before the weights change"
            )
        return parts

    def _clip_and_step(self) -> float:
        """Clip the gradients to ``max_grad_norm`` by their global norm and take the Adam step; the
        norm before clipping. One C++ call where it applies (:func:`mtnerve.fast.ppo.clip_adam_step`,
        the same arithmetic; the two PyTorch calls are mostly per-tensor overhead), else
        ``clip_grad_norm_`` and ``optimizer.step()``. A non-finite norm raises
        :class:`NonFiniteError` before the weights change."""
        if self.fused_step and fast.ppo.clip_adam_supports(self.optimizer):
            norm = fast.ppo.clip_adam_step(self.optimizer, self.cfg.max_grad_norm)
        else:
            norm = float(torch.nn.utils.clip_grad_norm_(self.params, self.cfg.max_grad_norm))
            if math.isfinite(norm):
                self.optimizer.step()
        if not math.isfinite(norm):
            raise NonFiniteError(f"gradient norm is {norm}; stopping before the weights change")
        return norm

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "lr": float(self.lr)}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.lr = float(state["lr"])
