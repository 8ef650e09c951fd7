"""Data-parallel scaling: env steps/s of the multi-task NerveNet run on K = 1, 2, 4, … processes
(``torchrun``, each rank on 1 thread) beside one process using all the threads; on a machine with a
GPU, also the PPO update's time there against the CPU.

    python tools/bench_scaling.py [--config configs/nervenet_multitask.yaml] [--steps 40960]
                                  [--ranks 1 2 4] [--threads N] [key=value ...]

Every run trains the same config for the same env steps (``env.envs_per_walker`` is the config's,
raised to the next multiple every K divides, so every K splits the same envs); a run's rate is its env steps over its iterations'
time, leaving out the first iteration (start-up: imports, the kernel build, first allocations).
Last line ``dp_speedup=<K=2 ÷ the best one-process CPU rate>`` (all threads, or K=1's one). Run it on an otherwise idle machine:
other processes on the cores make every figure meaningless.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent


def default_ranks(cores: int) -> list[int]:
    """1, 2, 4, … up to ``cores``, and ``cores`` itself."""
    ranks, k = [], 1
    while k <= cores:
        ranks.append(k)
        k *= 2
    return ranks + ([cores] if ranks[-1] != cores else [])


def rate(run_dir: Path) -> tuple[float, float]:
    """``(env steps/s, mean update seconds)`` over the run's iterations after the first."""
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    if len(rows) < 2:
        raise SystemExit(f"{run_dir}: fewer than 2 iterations; give more --steps")
    later = rows[1:]
    steps = later[-1]["global_step"] - rows[0]["global_step"]
    seconds = sum((r["global_step"] - p["global_step"]) / r["sps"] for p, r in zip(rows, later))
    return steps / seconds, sum(r["time/update_s"] for r in later) / len(later)


def config_envs(path: Path) -> int:
    """The config's ``env.envs_per_walker``."""
    import yaml

    return int(yaml.safe_load(Path(path).read_text())["env"]["envs_per_walker"])


def envs_for(wanted: int, ranks: list[int]) -> int:
    """The smallest count of envs per body at least ``wanted`` that every K of ``ranks`` divides: the
    config's own workload where it can be split, so the figures are those of the run it names."""
    step = math.lcm(*ranks)
    return -(-wanted // step) * step


def train_args(args: argparse.Namespace, envs: int, threads: int, device: str) -> list[str]:
    return [
        "train", "--config", str(args.config), "--total-steps", str(args.steps), *args.overrides,
        f"env.envs_per_walker={envs}", f"train.torch_threads={threads}", f"train.env_threads={threads}",
        "train.rollout_threads=1", "train.progress=false", "train.checkpoint_every=1000000", "train.keep_checkpoints=1",
        f"train.device={device}", "wandb.mode=disabled",
    ]  # fmt: skip


def run(cmd: list[str], run_dir: Path, threads: int) -> tuple[float, float]:
    env = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    done = subprocess.run([*cmd, "--run-dir", str(run_dir)], env=env, cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return rate(run_dir)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=REPO / "configs/nervenet_multitask.yaml")
    p.add_argument("--steps", type=int, default=40960, help="env steps of every run (default 40960)")
    p.add_argument("--ranks", type=int, nargs="+", help="process counts (default 1, 2, 4, … up to the cores)")
    p.add_argument(
        "--threads", type=int, default=os.cpu_count(), help="threads of the one-process run (default: the cores)"
    )
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides for every run")
    args = p.parse_args(argv)
    ranks = args.ranks or default_ranks(os.cpu_count() or 1)
    envs = envs_for(config_envs(args.config), ranks)
    print(f"config {args.config}, {args.steps} env steps per run, env.envs_per_walker={envs}, {os.cpu_count()} cores")
    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        one = [sys.executable, "-m", "mtnerve", *train_args(args, envs, args.threads, "cpu")]
        results["1 process"], cpu_update = run(one, Path(tmp) / "single", args.threads)
        print(f"1 process, {args.threads} threads: {results['1 process']:.0f} env steps/s (update {cpu_update:.3f} s)")
        for k in ranks:
            cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={k}", "-m",
                   "mtnerve", *train_args(args, envs, 1, "cpu")]  # fmt: skip
            results[f"K={k}"], _ = run(cmd, Path(tmp) / f"k{k}", 1)
            print(f"K={k} ranks, 1 thread each: {results[f'K={k}']:.0f} env steps/s")
        if torch.cuda.is_available():
            gpu = [sys.executable, "-m", "mtnerve", *train_args(args, envs, args.threads, "cuda")]
            results["1 process, CUDA update"], gpu_update = run(gpu, Path(tmp) / "cuda", args.threads)
            print(f"1 process, update on {torch.cuda.get_device_name()}: {results['1 process, CUDA update']:.0f} env "
                  f"steps/s (update {gpu_update:.3f} s; CPU {cpu_update:.3f} s: {cpu_update / gpu_update:.2f}x)")  # fmt: skip
    singles = [results["1 process"]] + (
        [results["K=1"]] if "K=1" in results else []
    )  # CPU only: the CUDA run is beside
    if "K=2" not in results:
        print("dp_speedup=nan (K=2 not run)")
        return 0
    print(f"dp_speedup={results['K=2'] / max(singles):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
