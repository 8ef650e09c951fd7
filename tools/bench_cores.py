"""How independent this machine's cores are for vector work: a 1-thread matmul loop pinned to CPU 0,
alone, with a busy Python loop pinned to CPU 1, and with another 1-thread matmul loop pinned to CPU 1.

    python tools/bench_cores.py [--size 512] [--reps 200] [--rounds 3]

On real separate cores the third time equals the first; on two hyperthreads of one core (or vCPUs a
hypervisor places so) the matmuls share one set of vector/AMX units and the loop runs up to 2× slower,
which caps what a second thread can give a compute-bound update. Prints the median times and, last,
``vector_share=<time with matmuls on the other CPU / time alone>``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import torch

_OTHER = {
    "spin": "import os\nos.sched_setaffinity(0, {1})\nwhile True:\n    pass\n",
    "matmul": (
        "import os, torch\nos.sched_setaffinity(0, {1})\ntorch.set_num_threads(1)\n"
        "b = torch.randn({n}, {n})\nwhile True:\n    b @ b\n"
    ),
}


def loop_ms(a: torch.Tensor, reps: int) -> float:
    t = time.perf_counter()
    for _ in range(reps):
        a @ a
    return (time.perf_counter() - t) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--reps", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    if not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2:
        print("needs Linux and at least 2 CPUs")
        return 1
    os.sched_setaffinity(0, {0})
    torch.set_num_threads(1)
    a = torch.randn(args.size, args.size)
    loop_ms(a, args.reps)  # warm-up
    times: dict[str, list[float]] = {"alone": [], "spin": [], "matmul": []}
    for _ in range(args.rounds):  # interleaved: the machine's speed drifts
        times["alone"].append(loop_ms(a, args.reps))
        for kind in ("spin", "matmul"):
            other = subprocess.Popen([sys.executable, "-c", _OTHER[kind].replace("{n}", str(args.size))])
            try:
                time.sleep(0.5)  # let it start
                times[kind].append(loop_ms(a, args.reps))
            finally:
                other.kill()
                other.wait()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.reps} x ({args.size}x{args.size}) fp32 matmuls on CPU 0, median of {args.rounds}: "
          f"alone {med['alone']:.0f} ms, CPU 1 spinning {med['spin']:.0f} ms, CPU 1 doing matmuls {med['matmul']:.0f} ms")  # fmt: skip
    print(f"vector_share={med['matmul'] / med['alone']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
