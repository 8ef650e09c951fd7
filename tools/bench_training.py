"""Training throughput: multi-task NerveNet PPO (ours) against Stable-Baselines3 PPO on Walker2d-v5.

Both run for the same number of env steps with the same torch thread count, rollout and updates
counted. Prints our time breakdown (env step, policy forward, PPO update), the update's achieved
GFLOP/s beside the machine's 1024×1024 fp32 matmul rate, a plain-list vs SyncVectorEnv stepping
comparison, the ceiling this machine puts on our rate (env stepping as measured plus every matmul
at the machine's faster matmul rate, fp32 or bf16, all else free), how much faster the update would
have to run for a ratio of 1, and as the last line ``sps_ratio_vs_sb3=<ours/theirs>``.

    python tools/bench_training.py [--config configs/nervenet_multitask.yaml] [--steps 20480] [--threads 1]
                                   [--repeats 3] [key=value ...]

``--threads N`` gives both sides N torch threads, and ours N env-stepping threads (``train.env_threads``;
SB3's DummyVecEnv steps its envs in one thread).

The machine this was written on is shared and drifts by tens of percent within minutes, so the two
sides run in ``--repeats`` pairs, alternating which goes first, and the ratio is the pairs' median.

SB3 comes from the ``bench`` extra: ``pip install -e .[bench]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("WANDB_MODE", "disabled")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import mtnerve  # noqa: E402, F401  (registers the environments)
from mtnerve import fast  # noqa: E402
from mtnerve.config import load_config  # noqa: E402
from mtnerve.envs.group import TaskEnvs, make_env_fn, task_morphologies  # noqa: E402
from mtnerve.models import build_model  # noqa: E402
from mtnerve.train import train  # noqa: E402


def matmul_gflops(threads: int, n: int = 1024, reps: int = 20, dtype: torch.dtype = torch.float32) -> float:
    """Achieved GFLOP/s of an n×n matmul in ``dtype`` (best of a few timings: the machine is shared)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(reps):
            a @ b
        best = min(best, (time.perf_counter() - t) / reps)
    return 2 * n**3 / best / 1e9


def forward_flops_per_sample(cfg) -> float:
    """Matmul FLOPs of one policy+value forward per sample of a minibatch of 64 samples per body,
    counted by ``torch.utils.flop_counter`` (2·m·n·k per matmul; elementwise work left out)."""
    from torch.utils.flop_counter import FlopCounterMode

    bodies = task_morphologies(cfg.env, body_nodes=cfg.model.body_nodes)
    policy = build_model(cfg.model, bodies)
    k = 64  # samples per body
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        policy([torch.randn(k, m.obs_dim) for m in bodies], list(range(len(bodies))), with_value=True)
    return counter.get_total_flops() / (k * len(bodies))


def bench_sb3(steps: int, threads: int) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(threads)
    env = make_vec_env("Walker2d-v5", n_envs=8, seed=0)
    model = PPO("MlpPolicy", env, n_steps=256, n_epochs=10, batch_size=64, device="cpu", seed=0, verbose=0)
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    elapsed = time.perf_counter() - t
    env.close()
    return model.num_timesteps / elapsed


def bench_vector_env(steps: int = 2000) -> tuple[float, float, float]:
    """Env steps/s of 2 Walker-Hopper envs on 1 thread: our TaskEnvs as a plain list with manual reset, as
    one MuJoCo Batch (the rollout's default), and gymnasium's SyncVectorEnv (same-step autoreset)."""
    from mtnerve.config import EnvConfig

    env_cfg = EnvConfig(walkers=["Hopper"], envs_per_walker=2)
    fn = make_env_fn(env_cfg, 0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps, 2, 3)).astype(np.float32)
    rates = []
    for batched in (False, True):
        task = TaskEnvs([fn, fn], batched=batched)
        task.reset(seed=0)
        t = time.perf_counter()
        for a in acts:
            task.step(a, 0)
        rates.append(2 * steps / (time.perf_counter() - t))
        task.close()
    vec = gym.vector.SyncVectorEnv([fn, fn], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    vec.reset(seed=0)
    t = time.perf_counter()
    for a in acts:
        vec.step(a)
    rates.append(2 * steps / (time.perf_counter() - t))
    vec.close()
    return rates[0], rates[1], rates[2]


def run_ours(cfg, flops: float) -> dict:
    """One training run of ``cfg`` in a temporary directory: steps/s and the time breakdown."""
    torch.set_num_threads(cfg.train.torch_threads)
    with tempfile.TemporaryDirectory() as tmp:
        result = train(cfg, Path(tmp) / "run")
        rows = [json.loads(line) for line in (Path(tmp) / "run" / "metrics.jsonl").read_text().splitlines()]
    wall = rows[-1]["time/total_s"]
    # Samples passed through forward+backward in the update (epochs may stop early on KL).
    steps_of = np.diff([0] + [r["global_step"] for r in rows])
    update_samples = int(sum(r["epochs"] * k for r, k in zip(rows, steps_of)))
    upd_s = sum(r["time/update_s"] for r in rows)
    return {
        "steps": result.global_step,
        "wall": wall,
        "sps": result.global_step / wall,
        "env_s": sum(r["time/env_s"] for r in rows),
        "pol_s": sum(r["time/policy_s"] for r in rows),
        "upd_s": upd_s,
        "update_samples": update_samples,
        "update_gflops": 3 * flops * update_samples / upd_s / 1e9,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/nervenet_multitask.yaml")
    parser.add_argument("--steps", type=int, default=20480, help="env steps for each side (>= 20k)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads for both, and env threads for ours (default: the config's)")  # fmt: skip
    parser.add_argument("--repeats", type=int, default=3,
                        help="pairs of runs, alternating which side goes first; the ratio is the median of the pairs'")  # fmt: skip
    parser.add_argument(
        "overrides", nargs="*", help="dotted config overrides for our side, e.g. train.precision=bfloat16"
    )
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")

    overrides = [f"train.total_steps={args.steps}", "train.progress=false", "wandb.mode=disabled",
                 "train.checkpoint_every=1000000"]  # fmt: skip
    if args.threads is not None:  # the update's torch threads and the rollout's env-stepping threads
        overrides += [f"train.torch_threads={args.threads}", f"train.env_threads={args.threads}"]
    overrides += args.overrides
    cfg = load_config(args.config, overrides)
    threads = cfg.train.torch_threads
    kernels_path = "fused C++" if fast.available() else "PyTorch ops"
    print(f"machine: {os.cpu_count()} cpus, torch {torch.__version__}, {threads} torch thread(s) for both sides "
          f"(ours: {cfg.train.rollout_threads} in the rollout's forward, {cfg.train.env_threads} stepping envs), precision {cfg.train.precision}, "
          f"NerveNet step: {kernels_path} (MTNERVE_KERNELS={fast.mode()})")  # fmt: skip
    print(f"config: {args.config}  model={cfg.model.kind}  bodies={cfg.env.walkers + cfg.env.xml_files}  "
          f"envs={cfg.env.num_envs}  batch={cfg.batch_steps}  epochs={cfg.ppo.epochs}  minibatch={cfg.ppo.minibatch_size}")  # fmt: skip

    plain_sps, batch_sps, vec_sps = bench_vector_env()
    print(f"env stepping (2 Walker-Hopper envs, 1 thread): plain list {plain_sps:.0f} steps/s, one MuJoCo Batch "
          f"{batch_sps:.0f} steps/s, SyncVectorEnv {vec_sps:.0f} steps/s")  # fmt: skip

    mm = matmul_gflops(threads)
    mm_bf16 = matmul_gflops(threads, dtype=torch.bfloat16)
    flops = forward_flops_per_sample(cfg)

    # The machine is shared and its speed drifts by tens of percent within minutes: run the two sides
    # in pairs, alternating which goes first, and take the median of the pairs' ratios.
    pairs = []
    for r in range(args.repeats):
        if r % 2 == 0:
            ours = run_ours(cfg, flops)
            theirs = bench_sb3(args.steps, threads)
        else:
            theirs = bench_sb3(args.steps, threads)
            ours = run_ours(cfg, flops)
        pairs.append((ours["sps"] / theirs, ours, theirs))
        print(f"pair {r + 1}/{args.repeats}: ours {ours['sps']:.0f} steps/s, sb3 {theirs:.0f} steps/s, "
              f"ratio {ours['sps'] / theirs:.2f}")  # fmt: skip
    ratio, ours, theirs = sorted(pairs, key=lambda p: p[0])[len(pairs) // 2]

    wall, env_s, pol_s, upd_s = ours["wall"], ours["env_s"], ours["pol_s"], ours["upd_s"]
    print(f"median pair, ours  ({cfg.model.kind}, {len(cfg.env.walkers) + len(cfg.env.xml_files)} bodies): "
          f"{ours['steps']} env steps in {wall:.1f} s = {ours['sps']:.0f} steps/s")  # fmt: skip
    other = wall - env_s - pol_s - upd_s
    print(f"  breakdown: env step {env_s:.1f} s ({env_s / wall:.0%}), policy forward {pol_s:.1f} s ({pol_s / wall:.0%}), "
          f"PPO update {upd_s:.1f} s ({upd_s / wall:.0%}), other {other:.1f} s")  # fmt: skip
    print(f"  env-only rate {ours['steps'] / env_s:.0f} steps/s; forward {pol_s / (ours['steps'] / cfg.env.num_envs) * 1e3:.2f} ms "
          f"per control step ({cfg.env.num_envs} envs)")  # fmt: skip
    g = ours["update_gflops"]
    print(f"  update: {flops / 1e6:.2f} MFLOP per sample forward (x3 fwd+bwd), {ours['update_samples']} sample passes, "
          f"{g:.1f} GFLOP/s achieved vs a 1024x1024 matmul at {mm:.1f} GFLOP/s fp32 ({g / mm:.0%}), "
          f"{mm_bf16:.1f} GFLOP/s bf16 ({g / mm_bf16:.0%})")  # fmt: skip
    # The best this machine could do: env stepping as measured, and the arithmetic of the rollout
    # forward (one pass per step) and of the update (3 passes per sample per epoch) at the machine's
    # faster matmul rate (bf16 where the CPU has bf16 units; on other AVX-512 CPUs bf16 is emulated
    # and the fp32 rate is the faster), with every elementwise op, gather and scatter free.
    n = ours["steps"]
    peak, peak_name = max((mm, "fp32"), (mm_bf16, "bf16"))
    floor_s = env_s + (n + 3 * ours["update_samples"]) * flops / (peak * 1e9)
    print(f"  ceiling: env step as measured + all matmul arithmetic at the {peak_name} peak ({peak:.0f} GFLOP/s), "
          f"everything else free: {n / floor_s:.0f} steps/s, ratio <= {n / floor_s / theirs:.2f}; the update alone "
          f"would have to run {upd_s / max(floor_s - env_s, 1e-9):.1f}x faster than now")  # fmt: skip
    # What a ratio of 1 asks of the update, with env stepping, the rollout forward and the rest as measured.
    left = n / theirs - (wall - upd_s)
    need = f"{upd_s / left:.2f}x faster than now" if left > 0 else "to take no time at all, and more"
    print(f"  for ratio 1, with the rest as measured, the update would have to run {need}")
    print(
        f"median pair, sb3   (PPO MlpPolicy, Walker2d-v5, 8 envs, n_steps 256, 10 epochs, batch 64): {theirs:.0f} steps/s"
    )
    print(f"sps_ratio_vs_sb3={ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
