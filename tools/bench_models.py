#!/usr/bin/env python
"""Training steps/s of model kinds side by side on one config: by default the multi-task setting of
``configs/nervenet_multitask.yaml`` with NerveNet (its fused C++ path where it builds) and the transformer.

    python tools/bench_models.py [--config configs/nervenet_multitask.yaml] [--kinds nervenet transformer]
                                 [--iterations 2] [--repeats 2] [key=value ...]

Each kind trains ``--iterations`` PPO iterations (rollout and update, as ``mtnerve train`` runs them) in
``--repeats`` rounds, the kinds' order alternating between rounds (the machine drifts); a kind's figure
is the median over the rounds of its env steps per second. The kinds after the first take the
config's model section with only ``model.kind`` changed, so their other options are their defaults
where the config names none. Run it on an idle machine (``python tools/campaign.py pause ...``).
The last line: ``<second>_sps_ratio_vs_<first>=<second's ÷ first's>``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("WANDB_MODE", "disabled")
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mtnerve.config import load_config  # noqa: E402
from mtnerve.train import train  # noqa: E402


def steps_per_second(config: str, kind: str, iterations: int, overrides: list[str]) -> float:
    cfg = load_config(config, [*overrides, f"model.kind={kind}", "train.progress=false", "wandb.mode=disabled"])
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        result = train(cfg, Path(tmp) / "run", max_iterations=iterations)
        return result.global_step / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(REPO / "configs" / "nervenet_multitask.yaml"))
    p.add_argument("--kinds", nargs="+", default=["nervenet", "transformer"])
    p.add_argument("--iterations", type=int, default=2, help="PPO iterations per kind and round (default 2)")
    p.add_argument("--repeats", type=int, default=2, help="rounds, the kinds' order alternating (default 2)")
    p.add_argument("overrides", nargs="*", metavar="key=value")
    args = p.parse_args(argv)
    if len(args.kinds) < 2:
        p.error("--kinds needs two kinds or more to compare")
    runs: dict[str, list[float]] = {k: [] for k in args.kinds}
    for r in range(args.repeats):
        for kind in args.kinds if r % 2 == 0 else list(reversed(args.kinds)):
            sps = steps_per_second(args.config, kind, args.iterations, args.overrides)
            runs[kind].append(sps)
            print(f"round {r + 1}: {kind:12s} {sps:7.1f} env steps/s", flush=True)
    median = {k: statistics.median(v) for k, v in runs.items()}
    for k, v in median.items():
        print(f"{k}: {v:.1f} env steps/s (median of {len(runs[k])})")
    first, second = args.kinds[0], args.kinds[1]
    print(f"{second}_sps_ratio_vs_{first}={median[second] / median[first]:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
