#!/usr/bin/env python
"""Learning curves per walker from run directories' metrics.jsonl.

    python tools/plot_runs.py RUN_DIR [RUN_DIR ...] --out FILE.png [--metric return] [--smooth 1]

One panel per walker (every walker of any run), one line per run, labelled "model kind (run name)";
x is the global step (env steps summed over all bodies), y the mean return of the last finished
episodes that the trainer logs as ``return/<walker>`` (``--metric length`` plots episode lengths,
``--metric distance`` the metres the torso travelled).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import yaml


def read_run(run_dir: Path, metric: str) -> tuple[str, dict[str, tuple[list[int], list[float]]]]:
    """``(label, {walker: (global steps, values)})`` of one run; torn or empty lines are skipped."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: no metrics.jsonl (not a run directory?)")
    kind = "?"
    if (run_dir / "config.yaml").is_file():
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text()) or {}
        kind = cfg.get("model", {}).get("kind", "?")
        if cfg.get("algo", "ppo") != "ppo":  # the learner too, where it is not PPO: "mlp, sac"
            kind = f"{kind}, {cfg['algo']}"
    curves: dict[str, tuple[list[int], list[float]]] = {}
    prefix = f"{metric}/"
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        for key, value in row.items():
            if key.startswith(prefix) and value is not None and math.isfinite(value):
                xs, ys = curves.setdefault(key[len(prefix) :], ([], []))
                xs.append(int(row["global_step"]))
                ys.append(float(value))
    return f"{kind} ({run_dir.resolve().name})", curves


def distinct_labels(labels: list[str], run_dirs: list[Path]) -> list[str]:
    """The runs' labels, each made distinct where two runs share one (folders of one name, or one run
    given twice) by adding the run's path."""
    return [f"{label[:-1]}: {Path(d)})" if labels.count(label) > 1 else label for label, d in zip(labels, run_dirs)]


def _smooth(ys: list[float], k: int) -> list[float]:
    if k <= 1:
        return ys
    return [sum(ys[max(0, i - k + 1) : i + 1]) / len(ys[max(0, i - k + 1) : i + 1]) for i in range(len(ys))]


def plot_runs(run_dirs: list[Path], out: Path, metric: str = "return", smooth: int = 1) -> Path:
    """Write :func:`figure` of the runs to ``out`` (PNG, PDF, SVG: by its suffix)."""
    import matplotlib.pyplot as plt

    fig = figure(run_dirs, metric, smooth)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def figure(run_dirs: list[Path], metric: str = "return", smooth: int = 1):
    """A panel per walker of any run, a line per run in that run's colour, a legend entry per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import EngFormatter

    runs = [read_run(Path(d), metric) for d in run_dirs]
    walkers = sorted({w for _, curves in runs for w in curves})
    if not walkers:
        raise ValueError(f"no {metric}/<walker> values in {[str(d) for d in run_dirs]}")
    for d, (_, curves) in zip(run_dirs, runs):
        if not curves:
            print(f"plot_runs: {d} has no {metric}/<walker> values yet; it has no line", file=sys.stderr)
    labels = distinct_labels([label for label, _ in runs], run_dirs)
    # One colour per run in every panel, and one legend entry per run (a single-task run has one panel).
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    color = [colors[i % len(colors)] for i in range(len(runs))]
    cols = min(len(walkers), 3)
    rows = math.ceil(len(walkers) / cols)
    # The legend gets as many columns as fit the figure's width (a label is about 2.2 in wide), and
    # rows of its own above the panels, so that no entry runs off a narrow (one-panel) figure.
    width = 4.2 * cols
    ncol = max(1, min(len(runs), int(width // 2.2)))
    legend_in = 0.1 + 0.22 * math.ceil(len(runs) / ncol)
    height = 3.2 * rows + legend_in
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    for ax, w in zip(axes.flat, walkers):
        for i, (_, curves) in enumerate(runs):
            if w in curves:
                xs, ys = curves[w]
                ax.plot(xs, _smooth(ys, smooth), color=color[i], lw=1.4)
        ax.set_title(w)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 150k, 1.5M: long step counts stay readable
        ax.set_xlabel("global step (env steps, all bodies)")
        ax.set_ylabel(f"episode {metric}")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(walkers) :]:
        ax.axis("off")
    handles = [Line2D([], [], color=c, lw=1.4, label=label) for c, label in zip(color, labels)]
    fig.legend(handles=handles, loc="upper center", ncol=ncol, frameon=False, fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - legend_in / height))
    return fig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    p.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p.add_argument("--metric", default="return", choices=["return", "length", "distance"])
    p.add_argument("--smooth", type=int, default=1, help="moving-average window in iterations (default 1: none)")
    args = p.parse_args(argv)
    try:
        out = plot_runs(args.run_dirs, args.out, args.metric, args.smooth)
    except (FileNotFoundError, ValueError) as exc:
        print(f"plot_runs: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
