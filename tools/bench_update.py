#!/usr/bin/env python
"""The PPO update's levers, A/B in one process (variants interleaved, so machine noise hits both).

    python tools/bench_update.py [--config configs/nervenet_multitask.yaml] [--reps 4]

On one fixed batch of random observations (2048 samples per body, the config's model) it times:

- one epoch of ``PPOUpdater.update`` on NerveNet's fused C++ step and on plain PyTorch ops
  (``mtnerve/fast/propagation.py``), each with float32 and with ``train.precision=bfloat16`` matmuls;
- the rollout's policy forward (2 envs per body) on both paths and under both precisions;
- the Adam step with PyTorch's fused kernel and with the per-parameter loop;
- one epoch at 1 and at 2 torch threads;
- the update's cost per sample at minibatches of 32, 64 and 128 samples per body;
- the PPO loss alone (forward and backward from a fixed policy output) per minibatch, in C++ and in PyTorch ops;
- minibatches of 2 samples per body (10 per update, so the per-update checks hardly count): the
  update's fixed cost per minibatch (Python, dispatch, the per-call floor of every matmul), which the
  real minibatch pays on top of its arithmetic;
- one bf16 minibatch as it is against four earlier variants, alternating every 5 minibatches: every
  other matmul of the update also through oneDNN's bf16 path (``torch.set_float32_matmul_precision
  ("medium")``, what ``train.precision=bfloat16`` used to set), the step's weight-gradient
  products on ``torch.mm`` instead of MKL's bf16 GEMM, the PPO loss in PyTorch ops, and clipping +
  Adam in PyTorch;
- single products (1 thread): small float32 matmuls in float32 and through oneDNN's bf16 path, and
  the joint type's bf16 weight-gradient product on MKL and on ``torch.mm``;
- the shares of one epoch's CPU time in matmuls, in the fused step's kernels and in everything else,
  in float32 and in bfloat16.

Prints the median of ``--reps`` interleaved timings each, ``bf16_update_speedup=<f32/bf16>`` (fused
path) and, last, ``fused_update_speedup=<pytorch/fused>`` (float32).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from mtnerve import fast
from mtnerve.config import load_config
from mtnerve.envs.group import task_morphologies
from mtnerve.models import build_model
from mtnerve.models.base import PolicyOutput, gaussian_log_prob
from mtnerve.ppo.buffer import TaskBatch
from mtnerve.ppo.ppo import PPOUpdater, make_minibatch, minibatch_indices, ppo_loss
from mtnerve.ppo.rollout import sample_actions
from mtnerve.precision import matmul_precision


def fixed_batches(policy, bodies, n: int) -> list[TaskBatch]:
    g = torch.Generator().manual_seed(0)
    out = []
    with torch.no_grad():
        for i, m in enumerate(bodies):
            obs = torch.randn(n, m.obs_dim, generator=g)
            res = policy([obs], [i])
            act = res.mean[0] + 0.5 * torch.randn(n, m.act_dim, generator=g)
            out.append(TaskBatch(obs, act, gaussian_log_prob(res.mean[0], res.log_std[0], act), res.value[0],
                                 torch.randn(n, generator=g), torch.randn(n, generator=g)))  # fmt: skip
    return out


def seconds(fn, repeat: int = 1) -> float:
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t) / repeat


def loss_only(policy, batches: list[TaskBatch], cfg, fused: bool = True) -> callable:
    """``ppo_loss`` and its backward on one minibatch, from a fixed policy output (the network not run):
    the C++ loss (``fused``) or the PyTorch-ops one."""
    sizes = [b.obs.shape[0] for b in batches]
    offsets = torch.tensor([0, *torch.tensor(sizes).cumsum(0).tolist()])
    mb = make_minibatch(batches, minibatch_indices(sizes, cfg.minibatch_size)[0], offsets)
    with torch.no_grad():
        out = policy(mb.obs, mb.tasks, with_value=True)
    leaves = [[x.clone().requires_grad_() for x in part] for part in (out.mean, out.log_std, out.value)]

    def fixed(*_args, **_kwargs) -> PolicyOutput:  # a fresh graph on the leaves at every call
        mean, log_std, value = ([x * 1 for x in part] for part in leaves)
        return PolicyOutput(mean=mean, log_std=log_std, value=value)

    return lambda: ppo_loss(fixed, mb, cfg, fused=fused)[0].backward()


def bf16_variants_ab(updater: PPOUpdater, one: list[TaskBatch], rounds: int) -> dict[str, float]:
    """One PPO minibatch (``one`` holds exactly one) under ``train.precision=bfloat16`` as it is and in
    earlier variants: every other matmul also through oneDNN's bf16 path (float32 matmul precision
    "medium", the previous scope of the setting), the weight-gradient products on ``torch.mm``
    instead of MKL's bf16 GEMM, the PPO loss in PyTorch ops instead of its C++ node, and clipping +
    Adam through ``clip_grad_norm_`` and ``torch.optim.Adam`` instead of one C++ call. The variants
    alternate every 5 minibatches for ``rounds`` rounds, so the machine's drift hits all; -> median
    ms per minibatch of each."""
    ext = fast.build.extension()
    before = torch.get_float32_matmul_precision()

    def setup(name: str) -> None:
        torch.set_float32_matmul_precision("medium" if name.startswith("every") else before)
        ext.set_mkl_weight_grad(not name.startswith("weight"))
        updater.fused_loss = not name.startswith("PPO loss")
        updater.fused_step = not name.startswith("clipping")

    names = ["as is", "every matmul via oneDNN bf16", "weight grads on torch.mm", "PPO loss in PyTorch ops",
             "clipping + Adam in PyTorch"]  # fmt: skip
    times: dict[str, list[float]] = {n: [] for n in names}
    try:
        with matmul_precision("bfloat16"):
            for r in range(rounds):
                for name in names if r % 2 == 0 else names[::-1]:
                    setup(name)
                    updater.update(one)
                    times[name].append(1e3 * seconds(lambda: updater.update(one), 5))
    finally:
        torch.set_float32_matmul_precision(before)
        ext.set_mkl_weight_grad(True)
        updater.fused_loss = updater.fused_step = True
    return {n: statistics.median(v) for n, v in times.items()}


def product_floors(reps: int = 200) -> dict[str, float]:
    """µs per call (best of 5) of the products behind two levers: small float32 matmuls in exact
    float32 (MKL) against oneDNN's bf16 path (float32 matmul precision "medium"), and the joint type's
    weight-gradient product ``(2304×384)ᵀ(2304×64)`` on bf16 tables through ``weight_grad`` on MKL
    against ``torch.mm``."""

    def best(fn, n: int) -> float:
        fn()
        return 1e6 * min(seconds(fn, n) for _ in range(5))

    out: dict[str, float] = {}
    before = torch.get_float32_matmul_precision()
    for m, k, n in ((64, 64, 64), (64, 17, 64), (10, 64, 384)):
        a, b = torch.randn(m, k), torch.randn(k, n)
        for name, setting in (("float32", "highest"), ("oneDNN bf16", "medium")):
            torch.set_float32_matmul_precision(setting)
            out[f"({m}, {k}) @ ({k}, {n}), {name} (us)"] = best(lambda a=a, b=b: a @ b, reps)
    torch.set_float32_matmul_precision(before)
    ext = fast.build.extension()
    if ext is not None:
        dG, h = torch.randn(2304, 384).bfloat16(), torch.randn(2304, 64).bfloat16()
        for name, on in (("MKL", True), ("torch.mm", False)):
            ext.set_mkl_weight_grad(on)
            out[f"weight grad (2304x384)^T (2304x64) bf16, {name} (us)"] = best(
                lambda: ext.weight_grad(dG, h), reps // 10
            )
        ext.set_mkl_weight_grad(True)
    return out


def time_shares(fn) -> str:
    """Shares of ``fn``'s CPU time (torch profiler, self time): ATen matmuls (also those the C++ step
    calls), the fused step's own time (its C++ kernels, MKL weight-gradient GEMMs and bookkeeping), the rest."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    mm = sum(e.self_cpu_time_total for e in events if e.key in ("aten::mm", "aten::addmm", "aten::bmm"))
    step = sum(e.self_cpu_time_total for e in events if e.key in ("_Step", "_StepBackward"))
    return (
        f"matmuls {mm / total:.0%}, fused-step kernels and weight-gradient GEMMs {step / total:.0%}, "
        f"everything else {1 - (mm + step) / total:.0%}"
    )


def update_setup(config: str):
    """``(cfg, bodies, policy, batches, updater)`` for timing one-epoch updates of ``config``'s model on
    :func:`fixed_batches` of 2048 samples per body (``tools/bench_threads.py`` uses it too)."""
    cfg = load_config(config, ["ppo.epochs=1", "ppo.lr=1e-7"])  # a tiny lr: the weights barely move
    bodies = task_morphologies(cfg.env, body_nodes=cfg.model.body_nodes)
    torch.manual_seed(0)
    policy = build_model(cfg.model, bodies)
    batches = fixed_batches(policy, bodies, 2048)
    updater = PPOUpdater(policy, cfg.ppo)
    updater.start_iteration(0.0)
    return cfg, bodies, policy, batches, updater


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/nervenet_multitask.yaml")
    parser.add_argument("--reps", type=int, default=4)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cfg, bodies, policy, batches, updater = update_setup(args.config)
    small = [torch.randn(2, m.obs_dim) for m in bodies]
    tasks = list(range(len(bodies)))

    def forward() -> None:
        with torch.inference_mode():
            sample_actions(policy, small, tasks)

    params = list(policy.parameters())
    for p in params:
        p.grad = torch.zeros_like(p)
    adams = {
        "fused": torch.optim.Adam(params, lr=0.0, fused=True),
        "loop": torch.optim.Adam(params, lr=0.0, foreach=False),
    }

    losses = {
        "fused C++": loss_only(policy, batches, cfg.ppo),
        "PyTorch ops": loss_only(policy, batches, cfg.ppo, fused=False),
    }
    times: dict[str, list[float]] = {}
    seconds(lambda: updater.update(batches))  # warm-up
    fused = fast.available()
    paths = ("cpp", "torch") if fused else ("torch",)
    names = {"cpp": "fused", "torch": "pytorch"}
    tiny = fixed_batches(policy, bodies, 20)  # 10 minibatches of 2 samples per body
    # updater.cfg is cfg.ppo itself: the variants below change its minibatch size and put this one back.
    minibatch = cfg.ppo.minibatch_size

    def tiny_update() -> None:
        updater.cfg.minibatch_size = 2 * len(bodies)
        try:
            updater.update(tiny)
        finally:
            updater.cfg.minibatch_size = minibatch

    for _ in range(args.reps):
        for path in paths:
            fast.set_mode(path)
            for precision in ("float32", "bfloat16"):
                with matmul_precision(precision):
                    key = f"{names[path]}, {precision}"
                    times.setdefault(f"update epoch, {key} (s)", []).append(seconds(lambda: updater.update(batches)))
                    times.setdefault(f"rollout forward, {key} (ms)", []).append(1e3 * seconds(forward, 100))
        fast.set_mode(paths[0])
        if fused:
            with matmul_precision("bfloat16"):
                times.setdefault("update, per minibatch of 2 samples per body, bf16 (ms)", []).append(
                    100 * seconds(tiny_update, 5)
                )
        for name, opt in adams.items():
            times.setdefault(f"Adam step, {name} (ms)", []).append(1e3 * seconds(opt.step, 50))
        for threads in (1, 2):
            torch.set_num_threads(threads)
            times.setdefault(f"update epoch, {threads} thread(s) (s)", []).append(
                seconds(lambda: updater.update(batches))
            )
        torch.set_num_threads(1)
        for k in (32, 64, 128):
            updater.cfg.minibatch_size = k * len(bodies)
            per = seconds(lambda: updater.update(batches)) / (2048 * len(bodies))
            times.setdefault(f"update per sample, minibatch {k} per body (us)", []).append(1e6 * per)
        updater.cfg.minibatch_size = minibatch
        for name, loss in losses.items():
            times.setdefault(f"PPO loss forward + backward, one minibatch, {name} (ms)", []).append(
                1e3 * seconds(loss, 100)
            )

    if fused:
        ab = bf16_variants_ab(updater, fixed_batches(policy, bodies, minibatch // len(bodies)), rounds=4 * args.reps)
        for name, ms in ab.items():
            times[f"one bf16 minibatch, {name} (ms)"] = [ms]
    for name, us in product_floors().items():
        times[name] = [us]
    med = {k: statistics.median(v) for k, v in times.items()}
    for k, v in med.items():
        print(f"{k:60s} {v:8.3f}")
    for precision in ("float32", "bfloat16"):
        with matmul_precision(precision):
            shares = time_shares(lambda: updater.update(batches))
        print(f"one update epoch on the {names[paths[0]]} path, {precision}, by op: " + shares)
    best = names[paths[0]]
    print(
        f"bf16_update_speedup={med[f'update epoch, {best}, float32 (s)'] / med[f'update epoch, {best}, bfloat16 (s)']:.2f}"
    )
    if not fused:
        print("fused_update_speedup=nan (the C++ kernels did not build; see the warning above)")
        return 1
    print(
        f"fused_update_speedup={med['update epoch, pytorch, float32 (s)'] / med['update epoch, fused, float32 (s)']:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
