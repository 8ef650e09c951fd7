#!/usr/bin/env python
"""The PPO update on 1 and 2 torch threads, on an idle machine and beside one busy process, and the
data-parallel alternative: two 1-thread processes, each on half of every minibatch.

    python tools/bench_threads.py [--config configs/nervenet_multitask.yaml] [--rounds 4]

On the fixed batch of ``tools/bench_update.py`` (2048 random samples per body, the config's model),
times one update epoch per setting and prints the median time per minibatch. The "busy" settings run
beside a second process that spins a Python loop on one CPU (another job on the machine, or a second
training run), started for them and stopped after. Settings alternate within each round, so the
machine's drift hits all of them.

On a 2-CPU machine a 2-thread update waits, at every one of its parallel regions, for the thread that
shares its CPU with the other process.

The "2 processes" setting starts two worker processes of this script on 1 thread each, released
together, each running an epoch at half the minibatch size (so each minibatch's graph holds half the
samples of every body). Their concurrent time per half minibatch is what a data-parallel update (two
processes, the gradients of their halves summed) would pay per minibatch before exchanging gradients:
an upper bound on its gain over one process on 2 threads, printed as ``data_parallel_gain``.

Prints, last, ``busy_2_over_1_thread=<2-thread / 1-thread time per minibatch beside the busy process>``
(above 1: one thread is faster there).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_update import update_setup  # noqa: E402


def worker(config: str, minibatch: int) -> int:
    """One data-parallel half: 1 thread, ``minibatch`` samples per minibatch. Prints ``ready``, waits
    for a line on stdin, runs one epoch and prints its ms per minibatch as JSON."""
    torch.set_num_threads(1)
    cfg, bodies, _, batches, updater = update_setup(config)
    updater.cfg.minibatch_size = minibatch
    updater.update(batches)  # warm-up (and the kernels' load)
    print("ready", flush=True)
    sys.stdin.readline()
    t = time.perf_counter()
    updater.update(batches)
    minibatches = -(-2048 * len(bodies) // minibatch)
    print(json.dumps({"ms": 1e3 * (time.perf_counter() - t) / minibatches}), flush=True)
    return 0


def two_processes(config: str, minibatch: int) -> float:
    """ms per half minibatch of the slower of two concurrent 1-thread workers at ``minibatch // 2``."""
    cmd = [sys.executable, __file__, "--config", config, "--worker", str(minibatch // 2)]
    procs = [subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        for p in procs:
            line = p.stdout.readline()
            if line.strip() != "ready":
                raise RuntimeError(f"data-parallel worker failed to start (exit {p.wait()})")
        for p in procs:  # release both together
            p.stdin.write("go\n")
            p.stdin.flush()
        return max(json.loads(p.stdout.readline())["ms"] for p in procs)
    finally:
        for p in procs:
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/nervenet_multitask.yaml")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        return worker(args.config, args.worker)
    cfg, bodies, _, batches, updater = update_setup(args.config)
    mb = cfg.ppo.minibatch_size
    minibatches = -(-2048 * len(bodies) // mb)
    torch.set_num_threads(1)
    updater.update(batches)  # warm-up (and the kernels' build)

    def ms_per_minibatch(threads: int) -> float:
        torch.set_num_threads(threads)
        t = time.perf_counter()
        updater.update(batches)
        return 1e3 * (time.perf_counter() - t) / minibatches

    times: dict[tuple[str, int], list[float]] = {}
    halves: list[float] = []
    for _ in range(args.rounds):
        for load in ("idle", "busy"):
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load == "busy" else None
            try:
                for threads in (1, 2):
                    times.setdefault((load, threads), []).append(ms_per_minibatch(threads))
            finally:
                if busy is not None:
                    busy.kill()
                    busy.wait()
        halves.append(two_processes(args.config, mb))
    torch.set_num_threads(1)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"config {args.config}: {minibatches} minibatches of {mb} per epoch, {args.rounds} rounds")
    for (load, threads), v in times.items():
        print(
            f"{load:4s}, {threads} thread(s): {med[(load, threads)]:7.1f} ms per minibatch  (all: {', '.join(f'{x:.1f}' for x in v)})"
        )
    half = statistics.median(halves)
    print(
        f"idle, 2 processes x 1 thread, {mb // 2} samples each: {half:7.1f} ms per minibatch  (all: {', '.join(f'{x:.1f}' for x in halves)})"
    )
    print(f"idle: 2 threads {med[('idle', 1)] / med[('idle', 2)]:.2f}x as fast as 1; "
          f"data_parallel_gain={med[('idle', 2)] / half:.2f} over 2 threads (before any gradient exchange)")  # fmt: skip
    print(f"busy_2_over_1_thread={med[('busy', 2)] / med[('busy', 1)]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
