#!/usr/bin/env python
"""Multi-task ÷ single-task return per walker, as in the NerveNet paper's Table 2.

    python tools/multitask_ratio.py --pair NerveNet runs/default-600k-s0 'runs/single-120k-nervenet-{walker}' \\
                                    --pair "MLP Sharing" runs/default-600k-mlp_sharing-s0 'runs/single-120k-mlp-{walker}'

Each ``--pair LABEL MULTI SINGLE`` names a multi-task run directory and a pattern of single-task run
directories (``{walker}`` is replaced by each walker of the multi-task run). A run's return on a walker
is the mean over its last ``--last`` logged iterations (default 40, as the paper's Table 2) of
``return/<walker>`` (each itself the mean of the latest finished episodes). Compare runs with the same
per-walker step budget and update schedule.

Prints a Markdown table (multi, single, ratio per walker, and the mean ratio per pair; a walker whose
single-task return is not positive, or that has no finished episode in either run, gets no ratio and
stays out of the mean, with a notice), writes it to ``--out`` if
given, then one ``mean_ratio[<label>]=<mean ratio>`` line per pair and, as the headline last line,
``mean_ratio=<the first pair's mean ratio>``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def final_returns(run_dir: Path, last: int) -> tuple[int, dict[str, float | None]]:
    """``(global step, {walker: mean of the last `last` logged returns})`` of one run; ``None`` for a
    walker the run logs ``return/<walker>`` for but never with a value (no episode of it finished)."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise SystemExit(f"error: {run_dir} has no metrics.jsonl (not a run directory?)")
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn last line of a killed run
    if not rows:
        raise SystemExit(f"error: {path} has no complete rows")
    series: dict[str, list[float]] = {}
    for row in rows:
        for key, value in row.items():
            if key.startswith("return/"):
                values = series.setdefault(key[len("return/") :], [])
                if value is not None and math.isfinite(value):
                    values.append(float(value))
    return int(rows[-1]["global_step"]), {w: sum(v[-last:]) / len(v[-last:]) if v else None for w, v in series.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", nargs=3, action="append", metavar=("LABEL", "MULTI", "SINGLE"), required=True)
    parser.add_argument(
        "--last", type=int, default=40, help="logged iterations averaged per run (default 40, the paper's)"
    )
    parser.add_argument("--out", type=Path, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    if args.last < 1:
        parser.error("--last must be at least 1")
    labels = [label for label, _, _ in args.pair]
    if len(set(labels)) < len(labels):  # each pair's mean_ratio[<label>] line must name one pair
        parser.error(f"each --pair needs a label of its own, got {labels}")

    lines, means = [], []
    for label, multi, pattern in args.pair:
        if "{walker}" not in pattern:
            parser.error(f"the single-task pattern {pattern!r} must contain {{walker}}")
        step, multi_ret = final_returns(Path(multi), args.last)
        lines += [f"**{label}**: multi-task `{multi}` ({step} steps) vs single-task `{pattern}`", "",
                  "| walker | multi-task | single-task (steps) | ratio |", "|---|---|---|---|"]  # fmt: skip
        ratios = []
        for walker, m in multi_ret.items():
            single_dir = Path(pattern.format(walker=walker))
            s_step, single_ret = final_returns(single_dir, args.last)
            if walker not in single_ret:
                raise SystemExit(f"error: {single_dir} logs no return for {walker}")
            s = single_ret[walker]
            if m is None or s is None:  # a run too short (or failed) to finish an episode of this walker
                which = {(True, False): "multi-task run", (False, True): "single-task run"}.get(
                    (m is None, s is None), "multi-task and single-task runs"
                )
                cells = [f"{r:.0f}" if r is not None else "–" for r in (m, s)]
                lines.append(
                    f"| {walker} | {cells[0]} | {cells[1]} ({s_step}) | n/a (no finished episode in the {which}) |"
                )
                print(f"multitask_ratio: {label}: no finished {walker} episode in the {which}; "
                      "it is left out of the mean", file=sys.stderr)  # fmt: skip
                continue
            if s <= 0:  # a ratio to a non-positive return means nothing: shown, left out of the mean
                lines.append(f"| {walker} | {m:.0f} | {s:.0f} ({s_step}) | n/a (single-task return <= 0) |")
                continue
            ratios.append(m / s)
            lines.append(f"| {walker} | {m:.0f} | {s:.0f} ({s_step}) | {m / s:.0%} |")
        means.append(sum(ratios) / len(ratios) if ratios else math.nan)
        lines += [f"| **mean** | | | **{means[-1]:.0%}** |", ""]
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table + "\n")
    for (label, _, _), mean in zip(args.pair, means):
        print(f"mean_ratio[{label}]={mean:.2f}")
    print(f"mean_ratio={means[0]:.2f}")  # the headline: the first pair's, as printed above it
    return 0


if __name__ == "__main__":
    sys.exit(main())
