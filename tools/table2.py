#!/usr/bin/env python
"""Table 2 of the NerveNet paper in our numbers, from a campaign's run directories, and its curves.

    python tools/table2.py configs/campaigns/table2.yaml configs/campaigns/table2_kl.yaml \
        --doc docs/RESULTS.md --plot docs/table2_curves.png

Each run directory of the campaign is classed by its resolved ``config.yaml``: a multi-task run (all
five walkers) by its model kind, a single-task run by its model kind and walker. A run's reward on a
walker is the mean over its last ``--last`` logged iterations (40, as the paper) of ``return/<walker>``
(each the mean of the latest finished episodes); metres per episode likewise from ``distance/<walker>``.
Multi-task runs of one model over several seeds are averaged (each seed is listed too): the finished
seeds alone once one has finished, so a seed still training does not pull the mean down. The ratio is
multi-task ÷ single-task of the same model (MLP Sharing's denominator is the single-task MLP), given
once the single-task run has finished; a run that has not reached its total is marked with the share
of it done.

Runs are also told apart by their learning-rate schedule (``ppo.lr_schedule``: the shipped configs'
"linear", or the paper's "kl_adaptive"). Where a walker has finished single-task runs of both, the
ratio divides by the better of them (the conservative reading, the headline's), and the ratio to the
linear run, the reading before the paper's rule was run, stands beside it in brackets: ``70% (/linear
95%)``.

Writes the Markdown between ``<!-- table2:begin -->`` and ``<!-- table2:end -->`` in ``--doc`` (or
prints it), and one learning-curve panel per walker to ``--plot``: every multi-task model (reward
against steps per walker, seeds averaged) with the single-task runs dashed beside them. The last line
printed is ``nervenet_mean_ratio=<value or nan>``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from campaign import load_campaign, metrics_rows, target_steps  # noqa: E402

WALKERS = ["HalfHumanoid", "Hopper", "Horse", "Ostrich", "Wolf"]
LABELS = {"nervenet": "NerveNet", "mlp_sharing": "MLP Sharing", "mlp_aggregation": "MLP Aggregation",
          "treenet": "TreeNet", "mlp": "MLP"}  # fmt: skip
SINGLE_OF = {"nervenet": "nervenet", "mlp_sharing": "mlp"}  # a multi-task model's single-task denominator
PAPER_RATIO = {  # Table 2 of the paper, per walker (WALKERS order), percent
    "mlp_sharing": [57.7, 62.0, 69.7, 48.2, 54.5],
    "treenet": [79.3, 98.0, 99.2, 57.4, 141.2],
    "nervenet": [96.3, 101.8, 106.4, 98.8, 105.9],
}
PAPER_MEAN = {"mlp_sharing": 58.6, "treenet": 94.8, "nervenet": 101.8}
BEGIN, END = "<!-- table2:begin -->", "<!-- table2:end -->"


@dataclass
class Run:
    name: str
    kind: str
    walkers: list[str]
    seed: int
    rows: list[dict]
    done: float  # share of the run's total steps reached
    schedule: str = "linear"  # ppo.lr_schedule

    @property
    def multitask(self) -> bool:
        return len(self.walkers) > 1

    def final(self, metric: str, walker: str, last: int) -> float | None:
        values = [r[f"{metric}/{walker}"] for r in self.rows[-last:] if r.get(f"{metric}/{walker}") is not None]
        return sum(values) / len(values) if values else None


def read_runs(*campaign_files: Path) -> list[Run]:
    runs = []
    for campaign_file in campaign_files:
        campaign = load_campaign(campaign_file)
        for spec in campaign.runs:
            run_dir = campaign.run_dir(spec)
            rows = metrics_rows(run_dir)
            if not rows:
                continue
            cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
            target = target_steps(run_dir) or 1
            schedule = cfg.get("ppo", {}).get("lr_schedule", "linear")
            runs.append(Run(spec.name, cfg["model"]["kind"], cfg["env"]["walkers"], cfg["train"]["seed"], rows,
                            rows[-1]["global_step"] / target, schedule))  # fmt: skip
    return runs


SCHEDULE_LABELS = {"linear": "", "kl_adaptive": " (KL-adaptive lr)", "constant": " (constant lr)"}


def _mean(xs: list[float | None]) -> float | None:
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def _fmt(x: float | None, digits: int = 0) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _progress(runs: list[Run]) -> str:
    share = min(r.done for r in runs)
    return "" if share >= 1 else f" (at {100 * share:.0f}%)"


def tables(runs: list[Run], last: int) -> tuple[str, float]:
    multi: dict[tuple[str, str], list[Run]] = {}
    single: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        if r.multitask:
            multi.setdefault((r.kind, r.schedule), []).append(r)
        else:
            single.setdefault((r.kind, r.walkers[0]), []).append(r)
    two = any(len({r.schedule for r in rs if r.done >= 1}) > 1 for rs in single.values())
    lines = [f"Reward: mean episode return over the last {last} iterations (metres per episode in brackets); "
             "ratio: multi-task ÷ single-task of the same model, the paper's in brackets"
             + (", over the better of the walker's single-task runs (linear and KL-adaptive lr), with the ratio "
                "to the linear one as `/linear`" if two else "") + ".", ""]  # fmt: skip
    lines.append("| model | " + " | ".join(WALKERS) + " | mean ratio |")
    lines.append("|---" * (len(WALKERS) + 2) + "|")
    nervenet_mean = math.nan
    for kind, schedule in [(k, s) for k in ["nervenet", "mlp_sharing", "mlp_aggregation", "treenet"]
                           for s in SCHEDULE_LABELS]:  # fmt: skip
        everyone = multi.get((kind, schedule))
        if not everyone:
            continue
        group = [r for r in everyone if r.done >= 1] or everyone  # the finished seeds, once there are any
        seeds = ", ".join(str(r.seed) for r in sorted(group, key=lambda r: r.seed))
        later = sorted(r.seed for r in everyone if r not in group)
        cells, ratios, linear_ratios = [], [], []
        for i, w in enumerate(WALKERS):
            ret = _mean([r.final("return", w, last) for r in group])
            dist = _mean([r.final("distance", w, last) for r in group])
            cell = f"{_fmt(ret)} ({_fmt(dist, 1)} m)"
            dens = {d.schedule: d.final("return", w, last) for d in single.get((SINGLE_OF.get(kind, ""), w), [])
                    if d.done >= 1 and d.final("return", w, last)}  # finished denominators only  # fmt: skip
            if ret is not None and dens and max(dens.values()) > 0:
                ratios.append(100 * ret / max(dens.values()))
                cell += f", {ratios[-1]:.0f}%"
                if len(dens) > 1 and dens.get("linear", 0) > 0:
                    linear_ratios.append(100 * ret / dens["linear"])
                    cell += f" (/linear {linear_ratios[-1]:.0f}%)"
            if kind in PAPER_RATIO:
                cell += f" [{PAPER_RATIO[kind][i]:.0f}%]"
            cells.append(cell)
        mean_ratio = sum(ratios) / len(ratios) if len(ratios) == len(WALKERS) else None
        if kind == "nervenet" and schedule == "linear" and mean_ratio is not None:
            nervenet_mean = mean_ratio
        paper = f" [{PAPER_MEAN[kind]:.1f}%]" if kind in PAPER_MEAN else ""
        if len(linear_ratios) == len(WALKERS):
            paper = f" (/linear {sum(linear_ratios) / len(linear_ratios):.1f}%)" + paper
        label = (f"{LABELS[kind]}{SCHEDULE_LABELS[schedule]} multi-task, seed{'s' if len(group) > 1 else ''} "
                 f"{seeds}{_progress(group)}")  # fmt: skip
        if later:
            label += f" (seed{'s' if len(later) > 1 else ''} {', '.join(map(str, later))} training: per seed below)"
        lines.append(
            f"| {label} | " + " | ".join(cells) + f" | {_fmt(mean_ratio, 1)}{'%' if mean_ratio else ''}{paper} |"
        )
    for kind, schedule in [(k, s) for k in ["nervenet", "mlp"] for s in SCHEDULE_LABELS]:
        cells, have = [], []
        for w in WALKERS:
            r = next((x for x in single.get((kind, w), []) if x.schedule == schedule), None)
            if r is None:
                cells.append("–")
                continue
            have.append(r)
            cells.append(
                f"{_fmt(r.final('return', w, last))} ({_fmt(r.final('distance', w, last), 1)} m){_progress([r])}"
            )
        if have:
            lines.append(
                f"| {LABELS[kind]}{SCHEDULE_LABELS[schedule]} single-task, seed 0 | " + " | ".join(cells) + " | |"
            )
    lines.append("")
    lines.append("Per seed (multi-task):")
    lines.append("")
    lines.append("| run | " + " | ".join(WALKERS) + " | steps |")
    lines.append("|---" * (len(WALKERS) + 2) + "|")
    for r in runs:
        if r.multitask:
            cells = [f"{_fmt(r.final('return', w, last))} ({_fmt(r.final('distance', w, last), 1)} m)" for w in WALKERS]
            lines.append(
                f"| {r.name} | " + " | ".join(cells) + f" | {r.rows[-1]['global_step']:,} ({100 * r.done:.0f}%) |"
            )
    return "\n".join(lines), nervenet_mean


def plot(runs: list[Run], out: Path, smooth: int = 5) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"nervenet": "tab:blue", "mlp_sharing": "tab:orange", "mlp_aggregation": "tab:green",
               "treenet": "tab:red", "mlp": "tab:orange"}  # fmt: skip
    fig, axes = plt.subplots(1, len(WALKERS), figsize=(4 * len(WALKERS), 3.4), sharex=True)
    for ax, w in zip(axes, WALKERS):
        for r in runs:
            if w not in r.walkers:
                continue
            pts = [
                (row["global_step"] / len(r.walkers), row[f"return/{w}"])
                for row in r.rows
                if row.get(f"return/{w}") is not None
            ]
            if not pts:
                continue
            xs, ys = zip(*pts)
            ys = [
                sum(ys[max(0, i - smooth + 1) : i + 1]) / len(ys[max(0, i - smooth + 1) : i + 1])
                for i in range(len(ys))
            ]
            style = "-" if r.multitask else "--"
            label = f"{LABELS[r.kind]} {'multi' if r.multitask else 'single'} s{r.seed}"
            ax.plot(xs, ys, style, color=colours[r.kind], alpha=0.9 if r.seed == 0 else 0.5, lw=1.2, label=label)
        ax.set_title(w)
        ax.set_xlabel("env steps on this walker")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"return (mean of {smooth} iterations)")
    handles = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(len(handles), 6), fontsize=8)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def write_between_markers(doc: Path, text: str, begin: str = BEGIN, end: str = END) -> None:
    body = doc.read_text() if doc.exists() else f"{begin}\n{end}\n"
    if begin not in body or end not in body:
        raise SystemExit(f"error: {doc} has no {begin} … {end} section to fill")
    head, rest = body.split(begin, 1)
    _, tail = rest.split(end, 1)
    doc.write_text(f"{head}{begin}\n{text}\n{end}{tail}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("campaign", type=Path, nargs="+",
                   help="campaign files, e.g. configs/campaigns/table2.yaml configs/campaigns/table2_kl.yaml")  # fmt: skip
    p.add_argument("--last", type=int, default=40, help="logged iterations averaged per run (default 40, the paper's)")
    p.add_argument("--doc", type=Path, help="Markdown file whose table2 section is rewritten (else printed)")
    p.add_argument("--plot", type=Path, help="PNG of the learning curves, one panel per walker")
    args = p.parse_args(argv)
    if args.last < 1:
        p.error("--last must be at least 1")
    runs = read_runs(*args.campaign)
    if not runs:
        raise SystemExit(f"error: no run of {' '.join(map(str, args.campaign))} has logged an iteration yet")
    text, nervenet_mean = tables(runs, args.last)
    if args.doc:
        write_between_markers(args.doc, text)
    else:
        print(text)
    if args.plot:
        plot(runs, args.plot)
    print(f"nervenet_mean_ratio={nervenet_mean:.1f}" if not math.isnan(nervenet_mean) else "nervenet_mean_ratio=nan")
    return 0


if __name__ == "__main__":
    sys.exit(main())
