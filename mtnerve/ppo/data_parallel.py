"""The PPO update of a data-parallel run: K processes computing the update of one process that holds
all the environments (DD-PPO's scheme, Wijmans et al. 2020, made exact for NerveNet's minibatches).

Every rank holds the rollout of its share of every body's envs: envs ``rank·m … rank·m + m − 1`` of
each body's ``n = K·m``. Each epoch's minibatches are drawn over the *whole* rollout with one
generator whose state every rank takes from rank 0 (:meth:`Shard.generator`), so every rank knows
every global minibatch and takes from it the samples it holds. Each rank's loss is its share of the
global minibatch's loss: the per-task weights ``1 / (G k_g)`` (or ``1 / B``) count the global
minibatch, and the advantages are normalised by the global minibatch's mean and std (every rank has
every advantage: one all-gather per update). The global loss is the sum of the shares, so its
gradient is the sum of the ranks' gradients: one all-reduce of the flat gradient (with the loss
parts) before the clip and Adam step, which then run identically on every rank.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from mtnerve.config import PPOConfig
from mtnerve.distributed import Comm
from mtnerve.ppo.buffer import TaskBatch

PART_NAMES = ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac")
MEAN_PARTS = ("approx_kl", "clipfrac")  # plain means over the samples a rank holds (the others: weighted sums)


@dataclasses.dataclass
class LocalMinibatch:
    """A rank's rows of one global minibatch: ``rows[i]`` its local rows of task ``tasks[i]`` with
    their advantages normalised by the global minibatch; ``group_sizes`` maps every task of the
    global minibatch to its sample count there (what the loss's weights count)."""

    tasks: list[int]
    rows: list[Tensor]
    advantages: list[Tensor]
    group_sizes: dict[int, int]
    samples: int  # rows held here
    total: int  # rows of the global minibatch


class Shard:
    """This rank's part of the run-wide rollout of ``num_tasks`` tasks × ``steps`` × ``world · envs`` envs.

    ``batches`` (local, per task ``(steps · envs, ...)``, row ``t · envs + j`` = step ``t`` of local env
    ``j``) stand for the global layout of one process, row ``t · n + c`` of run-wide env
    ``c = rank · envs + j``."""

    def __init__(self, comm: Comm, batches: list[TaskBatch], envs: int) -> None:
        self.comm, self.envs = comm, envs
        self.n = envs * comm.world
        self.num_tasks = len(batches)
        self.steps = batches[0].obs.shape[0] // envs
        self.global_sizes = [self.steps * self.n] * self.num_tasks
        self.offsets = torch.tensor([0] + self.global_sizes).cumsum(0)
        local = torch.stack([torch.cat([getattr(b, k) for b in batches]) for k in ("advantages", "values", "returns")])
        parts = comm.gather(local)  # K × (3, tasks · steps · envs)
        full = torch.stack(parts).view(comm.world, 3, self.num_tasks, self.steps, envs)
        # (K, 3, tasks, steps, m) → (3, tasks, steps, K, m): the one-process order of every task's samples
        self.advantages, self.values, self.returns = (
            full.permute(1, 2, 3, 0, 4).reshape(3, -1).to(batches[0].advantages.device)
        )

    def generator(self) -> torch.Generator:
        """A CPU generator in the state of rank 0's global torch generator, the same on every rank:
        the minibatch permutations rank 0 would have drawn itself. (The ranks keep their global
        generators in step, so it is each rank's own state too; taking rank 0's makes the
        minibatches the same on every rank even where they are not.)"""
        state = self.comm.broadcast(torch.get_rng_state())
        gen = torch.Generator()
        gen.set_state(state)
        return gen

    def finish(self, gen: torch.Generator) -> None:
        """Advance every rank's global generator past the draws made from ``gen`` (as one process's
        would be), keeping the ranks' generators in step for the next rollout's noise."""
        torch.set_rng_state(gen.get_state())

    def local_rows(self, idx: Tensor, cfg: PPOConfig) -> LocalMinibatch:
        """Global minibatch ``idx`` (indices into the concatenation of every task's global samples) →
        this rank's rows, grouped by task in the order one process would group them."""
        task_of = torch.searchsorted(self.offsets[1:], idx, right=True)
        groups = [(i, idx[task_of == i] - self.offsets[i]) for i in range(self.num_tasks)]
        groups = [(i, g) for i, g in groups if g.numel() > 0]
        adv_all = self.advantages[torch.cat([g + self.offsets[i] for i, g in groups])]
        normalise = cfg.norm_adv and adv_all.numel() > 1
        mean, std = (adv_all.mean(), adv_all.std()) if normalise else (None, None)
        out = LocalMinibatch([], [], [], {i: g.numel() for i, g in groups}, 0, idx.numel())
        for i, g in groups:
            t, c = g // self.n, g % self.n
            mine = (c // self.envs) == self.comm.rank
            if not mine.any():
                continue
            rows = t[mine] * self.envs + c[mine] % self.envs
            adv = self.advantages[g[mine] + self.offsets[i]]
            out.tasks.append(i)
            out.rows.append(rows)
            out.advantages.append((adv - mean) / (std + 1e-8) if normalise else adv)
            out.samples += rows.numel()
        return out


def loss_config(cfg: PPOConfig) -> PPOConfig:
    """The loss's config for a rank's share: its advantages come normalised by the global minibatch."""
    return dataclasses.replace(cfg, norm_adv=False)


def all_reduce_gradients(
    params: list[Tensor], comm: Comm, loss: Tensor, parts: dict[str, Tensor], share: float
) -> tuple[float, dict[str, float]]:
    """Sum every parameter's gradient over the ranks in one all-reduce of the flat gradient (with the
    loss and its parts), leaving each ``p.grad`` the global gradient, or None where no rank had one
    (as one process's autograd would, so Adam skips the same parameters). ``share`` = this rank's
    samples / the global minibatch's, the weight of its plain-mean parts. Returns the global loss and parts."""
    dev = params[0].device
    flags = torch.tensor([p.grad is not None for p in params], dtype=torch.float32, device=dev)
    scalars = torch.stack([loss.detach().float().to(dev)] + [
        parts[k].float().to(dev) * (share if k in MEAN_PARTS else 1.0) for k in PART_NAMES
    ])  # fmt: skip
    flat = torch.cat([p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), device=dev) for p in params])
    total = comm.sum(torch.cat([flat, flags, scalars]))
    grads, flags, scalars = total.split([flat.numel(), len(params), len(scalars)])
    for p, g, has in zip(params, grads.split([p.numel() for p in params]), flags.tolist()):
        p.grad = g.view_as(p) if has > 0 else None
    values = scalars.tolist()
    return values[0], dict(zip(PART_NAMES, values[1:]))
