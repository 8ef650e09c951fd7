#!/usr/bin/env python
"""Robustness sweep of checkpoints over mass and strength factors (NerveNet Table 3 form).

    python tools/robustness_sweep.py --checkpoint runs/A runs/B [--walkers Hopper Wolf] [--episodes 3]
        [--seed 0] --out DIR [--workers 2]

Writes DIR/results.csv, DIR/summary.md, DIR/robustness.png and DIR/cells.jsonl; rerun with the same
--out to finish an interrupted sweep (finished cells are not recomputed). See mtnerve/robustness.py.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    from mtnerve.robustness import DEFAULT_GRID

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", nargs="+", required=True, type=Path, help="checkpoint files or run dirs")
    p.add_argument("--walkers", nargs="+", help="walkers to sweep (default: those each checkpoint was trained on)")
    p.add_argument("--episodes", type=int, default=3, help="deterministic episodes per cell (default 3)")
    p.add_argument("--seed", type=int, default=0, help="episode i of every cell resets with seed S+i")
    p.add_argument("--out", type=Path, required=True, help="output folder (reused to resume)")
    p.add_argument("--workers", type=int, default=2, help="processes, one torch thread each (default 2)")
    p.add_argument(
        "--grid", nargs="+", type=float, default=list(DEFAULT_GRID), help="symmetric factors besides the study's"
    )
    p.add_argument("--no-study", action="store_true", help="only the --grid factors, not the study's levels")
    p.add_argument("--max-steps", type=int, help="cut episodes after this many steps (quick looks only)")
    return p


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import mtnerve  # noqa: F401  (registers the envs, sets MUJOCO_GL)
    from mtnerve.checkpoint import CheckpointError
    from mtnerve.robustness import run_sweep

    args = build_parser().parse_args(argv)
    if args.workers < 1:  # run_sweep checks --episodes and --max-steps (a ValueError, reported below)
        print("robustness_sweep: error: --workers must be at least 1", file=sys.stderr)
        return 2
    # A SIGTERM (a job scheduler, `kill`) stops the sweep as Ctrl-C does: the worker pool is terminated
    # on the way out instead of left running its cells, and the finished cells stay for a rerun.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        result = run_sweep(
            args.checkpoint,
            args.out,
            walkers=args.walkers,
            episodes=args.episodes,
            seed=args.seed,
            grid=args.grid,
            study=not args.no_study,
            workers=args.workers,
            max_steps=args.max_steps,
        )
    except (CheckpointError, ValueError) as exc:
        print(f"robustness_sweep: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"robustness_sweep: interrupted; finished cells are in {args.out / 'cells.jsonl'}, "
            "rerun the same command to compute the rest",
            file=sys.stderr,
        )
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(
        f"{len(result.computed)} cells computed, {result.skipped} already done; results in {result.out}",
        file=sys.stderr,
    )
    print((result.out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
