#!/usr/bin/env python
"""Does data-parallel training learn like one process? The same config and seeds, trained once as one
process and once under ``torchrun --nproc_per_node=K``, compared at the same steps.

    python tools/dp_learning_check.py [--config configs/default.yaml] [--seeds 0 1] [--ranks 2] \\
        [--out runs/dp-check] [--last 10] [--plot docs/dp_learning_check.png]

Each seed trains ``<out>/s<seed>-1proc`` (``mtnerve train``) and ``<out>/s<seed>-dp<K>`` (``torchrun
--standalone --nproc_per_node=K -m mtnerve train``); a run that has finished is kept, one that stopped is
resumed (both are SIGKILL-safe), so the command can be repeated until it is done. A run's return on a
walker is the mean over its last ``--last`` logged iterations of ``return/<walker>``, as in
``tools/multitask_ratio.py``.

K ranks replay the one-process run (the same exploration noise per env, the same normaliser
statistics each step, the same update), up to the order of float sums; MuJoCo's chaos amplifies
those last bits over a long run, so the two runs of a seed agree at first and later part like two
samples of one training procedure. The yardstick for what remains is the spread between seeds: the
table gives, per walker, the K-rank run's return minus the one-process run's of the same seed, and a
second table its mean and standard error over the seeds. The last line is
``dp_vs_1proc_mean_abs_diff=<mean |Δ| over walkers and seeds> seed_to_seed_mean_abs_diff=<the same
between the one-process runs of consecutive seeds>``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from multitask_ratio import final_returns  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def _rows(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    out = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn last line of a killed run
    return out


def _total_steps(run_dir: Path) -> int | None:
    import yaml

    path = run_dir / "config.yaml"
    return int(yaml.safe_load(path.read_text())["train"]["total_steps"]) if path.is_file() else None


def finished(run_dir: Path) -> bool:
    rows, total = _rows(run_dir), _total_steps(run_dir)
    return bool(rows) and total is not None and rows[-1]["global_step"] >= total


def train_command(config: Path, run_dir: Path, seed: int, ranks: int) -> list[str]:
    """The command that starts (or, with a checkpoint on disk, resumes) one run."""
    resume = any((run_dir / "checkpoints").glob("ckpt_*.pt")) if (run_dir / "checkpoints").is_dir() else False
    args = (
        ["--resume", str(run_dir)]
        if resume
        else ["--config", str(config), "--run-dir", str(run_dir), "--seed", str(seed)]
    )
    launcher = [sys.executable, "-m", "mtnerve"]
    if ranks > 1:
        launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}", "-m", "mtnerve"]  # fmt: skip
    return [*launcher, "train", *args, "train.progress=false"]


def run_all(config: Path, seeds: list[int], ranks: int, out: Path) -> dict[tuple[int, int], Path]:
    """Train every missing run, the one-process and the K-rank run of a seed side by side."""
    dirs = {(s, k): out / (f"s{s}-1proc" if k == 1 else f"s{s}-dp{k}") for s in seeds for k in (1, ranks)}
    env = dict(os.environ, WANDB_MODE=os.environ.get("WANDB_MODE", "disabled"))
    for s in seeds:
        procs = []
        for k in (1, ranks):
            run_dir = dirs[(s, k)]
            if finished(run_dir):
                print(f"{run_dir}: finished, kept", flush=True)
                continue
            run_dir.mkdir(parents=True, exist_ok=True)
            cmd = train_command(config, run_dir, s, k)
            print("$", " ".join(cmd), flush=True)
            log = open(run_dir.parent / f"{run_dir.name}.log", "a")
            procs.append((run_dir, subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)))
            log.close()
        for run_dir, proc in procs:
            if proc.wait() != 0:
                raise SystemExit(
                    f"error: {run_dir} stopped (exit {proc.returncode}); see {run_dir.parent / (run_dir.name + '.log')}"
                )
    return dirs


def plot(dirs: dict[tuple[int, int], Path], seeds: list[int], ranks: int, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    walkers = sorted({k[len("return/") :] for k in _rows(dirs[(seeds[0], 1)])[-1] if k.startswith("return/")})
    fig, axes = plt.subplots(1, len(walkers), figsize=(3.2 * len(walkers), 2.8), squeeze=False)
    for ax, w in zip(axes[0], walkers):
        for i, s in enumerate(seeds):
            for k, style in ((1, "-"), (ranks, "--")):
                rows = [r for r in _rows(dirs[(s, k)]) if r.get(f"return/{w}") is not None]
                label = f"seed {s}, " + ("1 process" if k == 1 else f"{k} ranks")
                ax.plot(
                    [r["global_step"] for r in rows],
                    [r[f"return/{w}"] for r in rows],
                    style,
                    color=f"C{i}",
                    label=label,
                )
        ax.set_title(w)
        ax.set_xlabel("env steps (all walkers)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("return")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2 * len(seeds), fontsize=8)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


def paired(diffs: list[float]) -> tuple[float, float]:
    """Mean and standard error over seeds of the K-rank minus one-process differences of one walker
    (SE NaN with fewer than two seeds)."""
    mean = statistics.fmean(diffs)
    if len(diffs) < 2:
        return mean, math.nan
    return mean, statistics.stdev(diffs) / math.sqrt(len(diffs))


def print_paired(finals: dict, walkers: list[str], seeds: list[int], ranks: int) -> None:
    """Per walker, the seeds' paired difference: its mean, standard error and their ratio (about
    ±2 or beyond is a difference that seed noise alone rarely makes; given from 3 seeds on, since
    the spread of two differences says little, and to be read loosely with few seeds)."""
    print(
        f"\n| walker | mean Δ ({ranks} ranks − 1 process) | SE over {len(seeds)} seeds | mean Δ ÷ SE | Δ ÷ 1-process return |"
    )
    print("|---|---|---|---|---|")
    for w in walkers:
        pairs = [(finals[(s, 1)].get(w), finals[(s, ranks)].get(w)) for s in seeds]
        pairs = [(one, dp) for one, dp in pairs if one is not None and dp is not None]
        if not pairs:
            continue
        mean, se = paired([dp - one for one, dp in pairs])
        base = sum(one for one, _ in pairs) / len(pairs)
        ratio = f"{mean / se:+.1f}" if len(pairs) >= 3 and se > 0 else "–"
        print(f"| {w} | {mean:+.0f} | {se:.0f} | {ratio} | {100 * mean / base:+.0f}% |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=REPO / "configs" / "default.yaml")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--ranks", type=int, default=2, help="data-parallel processes (default 2)")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "dp-check")
    parser.add_argument("--last", type=int, default=10, help="logged iterations averaged per run (default 10)")
    parser.add_argument("--plot", type=Path, help="also draw every run's learning curves here (PNG)")
    args = parser.parse_args(argv)
    if args.ranks < 2:
        parser.error(f"--ranks must be at least 2, got {args.ranks}")
    dirs = run_all(args.config, args.seeds, args.ranks, args.out)
    finals = {key: final_returns(d, args.last)[1] for key, d in dirs.items()}
    walkers = sorted(finals[(args.seeds[0], 1)])
    print(f"\nreturn: mean of the last {args.last} iterations; config {args.config}, {args.ranks} ranks\n")
    print("| walker | " + " | ".join(f"seed {s}: 1 proc / {args.ranks} ranks (Δ)" for s in args.seeds) + " |")
    print("|---|" + "---|" * len(args.seeds))
    dp_diffs, seed_diffs = [], []
    for w in walkers:
        cells = []
        for s in args.seeds:
            one, dp = finals[(s, 1)].get(w), finals[(s, args.ranks)].get(w)
            if one is None or dp is None:
                cells.append("–")
                continue
            dp_diffs.append(abs(dp - one))
            cells.append(f"{one:.0f} / {dp:.0f} ({dp - one:+.0f})")
        for a, b in zip(args.seeds, args.seeds[1:]):
            x, y = finals[(a, 1)].get(w), finals[(b, 1)].get(w)
            if x is not None and y is not None:
                seed_diffs.append(abs(x - y))
        print(f"| {w} | " + " | ".join(cells) + " |")
    print_paired(finals, walkers, args.seeds, args.ranks)
    if args.plot:
        plot(dirs, args.seeds, args.ranks, args.plot)
    mean = lambda xs: sum(xs) / len(xs) if xs else math.nan
    print(f"dp_vs_1proc_mean_abs_diff={mean(dp_diffs):.1f} seed_to_seed_mean_abs_diff={mean(seed_diffs):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
