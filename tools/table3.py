#!/usr/bin/env python
"""Table 3 of the NerveNet paper in our numbers, from the robustness sweeps under one folder.

    python tools/table3.py results/table3 --doc docs/RESULTS.md --plot docs/table3_robustness.png
    python tools/table3.py results/table3 results/table3_extra --walkers Horse Wolf Ostrich \
        --doc docs/RESULTS.md --section table3-hwo


Every ``cells.jsonl`` below the folder (one ``tools/robustness_sweep.py --out`` each, e.g. one per
checkpoint) is read and combined: per checkpoint, perturbed ÷ unperturbed mean return averaged over the
study's five levels per walker, the five walkers' average with its bootstrap standard error over the
episodes per cell, beside the paper's (``mtnerve.robustness.summary_markdown``). Writes the Markdown
between ``<!-- table3:begin -->`` and ``<!-- table3:end -->`` in ``--doc`` (``--section NAME``: between
``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``), or prints it, and the ratio against factor plot to
``--plot``. ``--walkers`` keeps those walkers' cells alone (the averages are then over them). The last line printed is ``nervenet_minus_mlp_sharing=<mass> <strength> <body_mass>``:
NerveNet's average ratio minus MLP Sharing's, in percentage points, over their checkpoints (nan until
both are swept), for the study's mass change, the strength change and the whole-body mass change.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from table2 import write_between_markers  # noqa: E402

from mtnerve.robustness import (  # noqa: E402
    KINDS,
    plot_sweep,
    read_cells,
    results_table,
    study_ratio_se,
    study_ratios,
    summary_markdown,
)


def read_sweeps(*folders: Path) -> list[dict]:
    """Every finished cell of every sweep under the ``folders`` (a cell's key includes its checkpoint)."""
    rows: list[dict] = []
    for folder in folders:
        for path in sorted(folder.rglob("cells.jsonl")):
            rows += list(read_cells(path).values())
    if not rows:
        raise SystemExit(f"error: no cells.jsonl under {', '.join(map(str, folders))}")
    return rows


def model_gap(rows: list[dict]) -> dict[str, float]:
    """``{kind: NerveNet's mean over checkpoints of its walker-average ratio − MLP Sharing's}`` (points)."""
    table = study_ratios(rows)
    out = {}
    for kind in KINDS:
        avg = {}
        for model in ("nervenet", "mlp_sharing"):
            vals = [
                float(np.nanmean(list(ws.values())))
                for (label, k), ws in table.items()
                if k == kind and label.split(" ")[0] == model
            ]
            avg[model] = float(np.mean(vals)) if vals else math.nan
        out[kind] = 100 * (avg["nervenet"] - avg["mlp_sharing"])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "folders", nargs="+", type=Path, help="folders holding the sweeps' output folders, e.g. results/table3"
    )
    p.add_argument("--walkers", nargs="+", help="only these walkers' cells (default: every walker swept)")
    p.add_argument("--doc", type=Path, help="Markdown file whose table3 section is rewritten (else printed)")
    p.add_argument(
        "--section", default="table3", help="the doc's section markers: <!-- NAME:begin/end --> (default table3)"
    )
    p.add_argument("--plot", type=Path, help="PNG of ratio against factor, a panel per walker and kind")
    args = p.parse_args(argv)
    cells = read_sweeps(*args.folders)
    if args.walkers:
        cells = [c for c in cells if c["walker"] in args.walkers]
        if not cells:
            raise SystemExit(f"error: no cell of the walkers {args.walkers} in the sweeps")
    episodes = sorted({c["episodes"] for c in cells})
    seeds = sorted({c["seed"] for c in cells})
    rows = results_table(cells)
    text = summary_markdown(rows, episodes[0], seeds[0], None, study_ratio_se(cells))
    lines = text.splitlines()[2:]  # drop the page title: the section sits inside RESULTS.md
    lines = [("#" + x if x.startswith("## ") else x) for x in lines]
    if len(episodes) > 1 or len(seeds) > 1:
        lines.insert(
            0, f"Sweeps with different settings are combined: episodes per cell {episodes}, first seeds {seeds}.\n"
        )
    text = "\n".join(lines).strip() + "\n"
    if args.doc:
        write_between_markers(args.doc, text, f"<!-- {args.section}:begin -->", f"<!-- {args.section}:end -->")
        print(f"wrote the {args.section} section of {args.doc}")
    else:
        print(text)
    if args.plot:
        plot_sweep(rows, args.plot)
        print(f"wrote {args.plot}")
    gap = model_gap(rows)
    print("nervenet_minus_mlp_sharing=" + " ".join(f"{gap[k]:.1f}" for k in KINDS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
