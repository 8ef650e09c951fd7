#!/usr/bin/env python
"""The PPO update on 1 and 2 torch threads, on an idle machine and beside one busy process.

    python tools/bench_threads.py [--config configs/nervenet_multitask.yaml] [--rounds 4]

On the fixed batch of ``tools/bench_update.py`` (2048 random samples per body, the config's model),
times one update epoch per setting and prints the median time per minibatch. The "busy" settings run
beside a second process that spins a Python loop on one CPU (another job on the machine, or a second
training run), started for them and stopped after. Settings alternate within each round, so the
machine's drift hits all of them.

On a 2-CPU machine a 2-thread update waits, at every one of its parallel regions, for the thread that
shares its CPU with the other process. Prints, last, ``busy_2_over_1_thread=<2-thread / 1-thread time
per minibatch beside the busy process>`` (above 1: one thread is faster there).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_update import update_setup  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/nervenet_multitask.yaml")
    parser.add_argument("--rounds", type=int, default=4)
    args = parser.parse_args(argv)
    cfg, bodies, _, batches, updater = update_setup(args.config)
    minibatches = -(-2048 * len(bodies) // cfg.ppo.minibatch_size)
    torch.set_num_threads(1)
    updater.update(batches)  # warm-up (and the kernels' build)

    def ms_per_minibatch(threads: int) -> float:
        torch.set_num_threads(threads)
        t = time.perf_counter()
        updater.update(batches)
        return 1e3 * (time.perf_counter() - t) / minibatches

    times: dict[tuple[str, int], list[float]] = {}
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
    torch.set_num_threads(1)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"config {args.config}: {minibatches} minibatches of {cfg.ppo.minibatch_size} per epoch, {args.rounds} rounds")
    for (load, threads), v in times.items():
        print(f"{load:4s}, {threads} thread(s): {med[(load, threads)]:7.1f} ms per minibatch  (all: {', '.join(f'{x:.1f}' for x in v)})")
    print(f"idle: 2 threads {med[('idle', 1)] / med[('idle', 2)]:.2f}x as fast as 1")
    print(f"busy_2_over_1_thread={med[('busy', 2)] / med[('busy', 1)]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
