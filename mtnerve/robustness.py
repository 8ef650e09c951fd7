"""Robustness sweep: returns of checkpoints on walkers with scaled mass and strength, as in NerveNet's Table 3.

For each checkpoint and walker the sweep evaluates the unperturbed body and each mass and strength
factor (:data:`STUDY_LEVELS`, the original study's five levels per walker turned into factors, plus a
symmetric grid), with fixed seeds and deterministic actions, and reports each return as a ratio to
the unperturbed body's return.

Three kinds of perturbation, each at the study's levels divided by the original value:

- ``mass``: the study's own: the *density* of the parts it changed (the whole Hopper and
  HalfHumanoid, only the torso of the cheetah-like Horse and Wolf and of the Ostrich:
  :data:`STUDY_MASS_BODIES`). With the geometry fixed that is the parts' mass and inertia times the
  factor (``WalkerEnv(mass_scale=..., mass_bodies=...)``), so "Horse torso density 500 → 600" is
  "Horse torso mass × 1.2".
- ``strength``: every actuator's gear times the factor (``strength_scale``), as the study.
- ``body_mass``: the mass and inertia of the *whole* body times the factor, a harsher test than the
  study's on Horse, Wolf and Ostrich (the same as ``mass`` on Hopper and HalfHumanoid, whose cells
  are shared).

Each finished cell (checkpoint, walker, mass factor, strength factor, episodes, seed) is appended
to ``cells.jsonl`` in the output folder and flushed, so an interrupted sweep rerun with the same
folder computes only the missing cells. Cells run on ``workers`` processes (one torch thread each).
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_GRID", "KINDS", "STUDY_LEVELS", "STUDY_MASS_BODIES", "SweepResult", "factors_for", "run_sweep"]

# The original study's five levels per walker, as (original value, levels) of the perturbed quantity.
_STUDY_RAW: dict[str, dict[str, tuple[float, tuple[float, ...]]]] = {
    "Hopper": {"mass": (1000, (950, 900, 850, 800, 750)), "strength": (200, (250, 300, 350, 400, 450))},
    "HalfHumanoid": {"mass": (1000, (1100, 1200, 1300, 1400, 1500)), "strength": (100, (150, 200, 250, 300, 350))},
    "Horse": {"mass": (500, (600, 700, 800, 900, 1000)), "strength": (100, (90, 80, 70, 60, 50))},
    "Wolf": {"mass": (500, (600, 700, 800, 900, 1000)), "strength": (100, (90, 80, 70, 60, 50))},
    "Ostrich": {"mass": (300, (350, 400, 450, 500, 550)), "strength": (100, (90, 80, 70, 60, 50))},
}
STUDY_LEVELS: dict[str, dict[str, tuple[float, ...]]] = {
    w: {kind: tuple(round(v / base, 6) for v in levels) for kind, (base, levels) in kinds.items()}
    for w, kinds in _STUDY_RAW.items()
}
# The bodies whose density the study changed (absent: the whole body).
STUDY_MASS_BODIES: dict[str, tuple[str, ...]] = {"Horse": ("torso",), "Wolf": ("torso",), "Ostrich": ("torso",)}
DEFAULT_GRID: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5)
KINDS = ("mass", "strength", "body_mass")
KIND_TITLES = {"mass": "mass (the study's parts)", "strength": "strength", "body_mass": "whole-body mass"}
CELLS_FILE = "cells.jsonl"

# Table 3 of the NerveNet paper (perturbed ÷ original, averaged over the five walkers), for the summary.
PAPER_TABLE3 = {"mlp": {"mass": 0.6037, "strength": 0.2499}, "nervenet": {"mass": 0.8573, "strength": 0.3682}}


def study_levels(walker: str, kind: str) -> tuple[float, ...]:
    """The study's five factors of ``walker`` for ``kind`` (``body_mass`` takes the mass levels); () if none."""
    return STUDY_LEVELS.get(walker, {}).get("mass" if kind == "body_mass" else kind, ())


def mass_bodies_for(walker: str, kind: str) -> tuple[str, ...] | None:
    """The bodies a ``kind`` cell of ``walker`` scales the mass of (None: every body, or no mass change)."""
    return STUDY_MASS_BODIES.get(walker) if kind == "mass" else None


def perturbation(walker: str, kind: str, factor: float) -> tuple[float, float, tuple[str, ...] | None]:
    """``(mass factor, strength factor, mass bodies as a key)`` of a ``kind`` cell of ``walker`` at ``factor``."""
    if kind == "strength":
        return (1.0, factor, None)
    return (factor, 1.0, _bodies_key(mass_bodies_for(walker, kind), factor))


def factors_for(walker: str, kind: str, grid: Sequence[float] = DEFAULT_GRID, study: bool = True) -> list[float]:
    """The sorted factors swept for ``walker`` and ``kind`` (one of :data:`KINDS`), always including 1.0."""
    fs = set(round(float(f), 6) for f in grid) | {1.0}
    if study:
        fs |= set(study_levels(walker, kind))
    return sorted(fs)


# ---------------------------------------------------------------------- cells
@dataclass(frozen=True)
class Cell:
    """One evaluation of the sweep: a checkpoint on a walker at (mass, strength) factors."""

    checkpoint: str
    walker: str
    mass: float
    strength: float
    episodes: int
    seed: int
    max_steps: int | None = None
    mass_bodies: tuple[str, ...] | None = None  # the bodies ``mass`` applies to (None: all)

    @property
    def key(self) -> tuple:
        """The key its ``cells.jsonl`` row is found by (:func:`_cell_key` of the row)."""
        return _cell_key(asdict(self))


def _bodies_key(bodies, mass: float) -> tuple[str, ...] | None:
    """Where a mass factor applies, as a key: None for the whole body, and for a cell whose mass is unchanged."""
    return None if bodies is None or round(mass, 6) == 1.0 else tuple(bodies)


def _place(row: dict) -> tuple:
    """``(checkpoint, walker, mass, strength, mass bodies)``: a row's place in the sweep, settings aside
    (a row without ``mass_bodies``, from before the field, scaled the whole body)."""
    m = round(row["mass"], 6)
    return (row["checkpoint"], row["walker"], m, round(row["strength"], 6), _bodies_key(row.get("mass_bodies"), m))


def _cell_key(row: dict) -> tuple:
    """A cells.jsonl row's key: its place and the evaluation's settings."""
    return (*_place(row), row["episodes"], row["seed"], row.get("max_steps"))


def read_cells(path: Path) -> dict[tuple, dict]:
    """Finished cells in ``path`` by key; a line torn by a kill is ignored (that cell reruns)."""
    done: dict[tuple, dict] = {}
    if not path.exists():
        return done
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            done[_cell_key(row)] = row
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    return done


class _CellsWriter:
    """Appends one JSON line per finished cell, flushed and fsynced so an interruption loses at most one cell."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torn = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
        self.f = open(path, "a")
        if torn:  # start on a fresh line after a line cut by a kill
            self.f.write("\n")

    def write(self, row: dict) -> None:
        self.f.write(json.dumps(row) + "\n")
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


# ---------------------------------------------------------------------- workers
_POLICIES: dict = {}  # per process: checkpoint path → LoadedPolicy


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _run_cell(cell: Cell) -> dict:
    """Evaluate one cell (in a worker process, or in this one)."""
    from mtnerve.envs import env_id
    from mtnerve.evaluate import evaluate
    from mtnerve.inference import load_policy

    policy = _POLICIES.get(cell.checkpoint)
    if policy is None:
        policy = _POLICIES[cell.checkpoint] = load_policy(cell.checkpoint)
    bodies = _bodies_key(cell.mass_bodies, cell.mass)
    r = evaluate(policy, env_id(cell.walker), episodes=cell.episodes, seed=cell.seed, mass_scale=cell.mass,
                 mass_bodies=bodies, strength_scale=cell.strength, max_steps=cell.max_steps)  # fmt: skip
    return {
        "checkpoint": cell.checkpoint, "model": policy.model_kind, "walker": cell.walker, "mass": cell.mass,
        "mass_bodies": None if bodies is None else list(bodies),
        "strength": cell.strength, "episodes": cell.episodes, "seed": cell.seed, "max_steps": cell.max_steps,
        "mean": r.mean_return, "std": r.std_return, "returns": r.returns, "lengths": r.lengths,
        "distances": r.distances,
    }  # fmt: skip


# ---------------------------------------------------------------------- the sweep
@dataclass
class SweepResult:
    """rows: the results table (one dict per checkpoint, walker, kind, factor); computed: cells run by this call."""

    out: Path
    rows: list[dict]
    computed: list[Cell] = field(default_factory=list)
    skipped: int = 0


def _label(checkpoint: str, model: str) -> str:
    """``model (run name)``, the run name being the folder above ``checkpoints/``."""
    p = Path(checkpoint)
    run = p.parent.parent.name if p.parent.name == "checkpoints" else p.stem
    return f"{model} ({run})"


def checkpoint_labels(pairs: Sequence[tuple[str, str]]) -> dict[str, str]:
    """``{checkpoint: label}`` for ``(checkpoint, model)`` pairs, one distinct label each: ``model (run)``,
    with the checkpoint's file name added where two share a run name (two checkpoints of one run, or
    two runs in folders of one name), and its whole path where even that repeats. The summary and
    the plot group by label, so a shared label would average different checkpoints together."""
    ckpts = dict(pairs)
    base = {c: _label(c, m) for c, m in ckpts.items()}
    labels = {c: f"{v[:-1]}, {Path(c).stem})" if list(base.values()).count(v) > 1 else v for c, v in base.items()}
    return {c: f"{ckpts[c]} ({c})" if list(labels.values()).count(v) > 1 else v for c, v in labels.items()}


def run_sweep(
    checkpoints: Sequence[str | Path],
    out: str | Path,
    *,
    walkers: Sequence[str] | None = None,
    episodes: int = 3,
    seed: int = 0,
    grid: Sequence[float] = DEFAULT_GRID,
    study: bool = True,
    workers: int = 2,
    max_steps: int | None = None,
    progress: bool = True,
    plots: bool = True,
) -> SweepResult:
    """Sweep every checkpoint × walker × factor; write ``cells.jsonl``, ``results.csv``, ``summary.md`` and
    ``robustness.png`` into ``out``. Cells already in ``out/cells.jsonl`` with the same settings are not rerun.

    ``walkers`` default to the walkers each checkpoint was trained on that have study levels.
    """
    from tqdm import tqdm

    from mtnerve.assets import portable_path
    from mtnerve.inference import load_policy
    from mtnerve.morphology import Morphology
    from mtnerve.walkers import WALKER_SPECS, WALKERS

    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be at least 1 (or None: whole episodes), got {max_steps}")
    out = Path(out)
    # Load every checkpoint and check it drives every walker asked of it here first: bad paths and
    # bodies a model cannot drive (an MLP's unseen walker) fail before any work, and run dirs resolve to one file.
    resolved: list[tuple[str, str, list[str]]] = []
    for c in checkpoints:
        p = load_policy(c)
        trained = [m.name for m in p.morphologies if m.name in WALKERS]
        ws = list(walkers) if walkers else trained
        unknown = [w for w in ws if w not in WALKERS]
        if unknown:
            raise ValueError(f"unknown walkers {unknown}; choose from {list(WALKERS)}")
        for w in ws:
            p.check(Morphology.from_xml(WALKER_SPECS[w].xml_path, name=w))
        # Recorded relative to the working directory (the repository, for the committed studies), so a
        # results table names no path of this machine's and resumes from any clone.
        resolved.append((portable_path(p.path), p.model_kind, ws))
    out.mkdir(parents=True, exist_ok=True)

    cells: list[Cell] = []
    for ckpt, _, ws in resolved:
        for w in ws:
            places = {perturbation(w, kind, f) for kind in KINDS for f in factors_for(w, kind, grid, study)}
            cells += [
                Cell(ckpt, w, m, s, episodes, seed, max_steps, b)
                for m, s, b in sorted(places, key=lambda p: (p[0], p[1], p[2] or ()))
            ]

    path = out / CELLS_FILE
    done = read_cells(path)
    todo = [c for c in cells if c.key not in done]
    result = SweepResult(out, [], skipped=len(cells) - len(todo))
    writer = _CellsWriter(path)
    bar = tqdm(total=len(cells), initial=result.skipped, desc="robustness cells", unit="cell", disable=not progress)
    try:
        if workers <= 1 or len(todo) <= 1:
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                for cell in todo:
                    row = _run_cell(cell)
                    writer.write(row), done.update({cell.key: row}), result.computed.append(cell), bar.update(1)
            finally:
                torch.set_num_threads(threads)
        else:
            # spawn, not fork: a forked child of a process that has run torch can deadlock in its thread pool.
            with mp.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
                for row in pool.imap_unordered(_run_cell, todo):
                    cell = next(c for c in todo if c.key == _cell_key(row))
                    writer.write(row), done.update({cell.key: row}), result.computed.append(cell), bar.update(1)
    finally:
        bar.close()
        writer.close()

    cell_rows = [done[c.key] for c in cells]
    result.rows = results_table(cell_rows, grid, study)
    write_results_csv(result.rows, out / "results.csv")
    se = study_ratio_se(cell_rows) if study else None
    (out / "summary.md").write_text(summary_markdown(result.rows, episodes, seed, max_steps, se))
    if plots:
        plot_sweep(result.rows, out / "robustness.png")
    return result


# ---------------------------------------------------------------------- tables
def results_table(cell_rows: Sequence[dict], grid: Sequence[float] = DEFAULT_GRID, study: bool = True) -> list[dict]:
    """One row per (checkpoint, walker, kind, factor) with the mean, std, and ratio to factor 1.0's mean.

    A cell belongs to every kind whose perturbation it is (Hopper's whole-body mass cells to ``mass``
    and ``body_mass``; the unperturbed cell to all three). The ratio is NaN where the unperturbed mean
    return is not positive (a ratio of it means nothing)."""
    by = {_place(r): r for r in cell_rows}
    labels = checkpoint_labels([(r["checkpoint"], r["model"]) for r in cell_rows])
    rows = []
    for (ckpt, walker, m, s, bodies), r in by.items():
        if m != 1.0 and s != 1.0:
            continue
        base = by.get((ckpt, walker, 1.0, 1.0, None))
        ratio = r["mean"] / base["mean"] if base is not None and base["mean"] > 0 else math.nan
        if (m, s) == (1.0, 1.0):
            kinds = [(k, 1.0) for k in KINDS]
        elif s == 1.0:
            kinds = [(k, m) for k in ("mass", "body_mass") if mass_bodies_for(walker, k) == bodies]
        else:
            kinds = [("strength", s)]
        for kind, factor in kinds:
            levels = study_levels(walker, kind)
            in_study = study and factor in levels
            in_grid = factor in {round(g, 6) for g in grid} or factor == 1.0
            rows.append({
                "checkpoint": ckpt, "model": r["model"], "walker": walker, "kind": kind, "factor": factor,
                "mean": r["mean"], "std": r["std"], "ratio": ratio,
                "source": "study+grid" if in_study and in_grid else "study" if in_study else "grid",
                "episodes": r["episodes"], "label": labels[ckpt],
            })  # fmt: skip
    rows.sort(key=lambda x: (x["checkpoint"], x["walker"], x["kind"], x["factor"]))
    return rows


def write_results_csv(rows: Sequence[dict], path: Path) -> None:
    cols = ["checkpoint", "model", "walker", "kind", "factor", "mean", "std", "ratio", "source", "episodes"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def study_ratios(rows: Sequence[dict]) -> dict[tuple[str, str], dict[str, float]]:
    """``{(label, kind): {walker: mean ratio over the study's levels}}`` (the paper's Table 3 form)."""
    acc: dict[tuple[str, str], dict[str, list[float]]] = {}
    for r in rows:
        if "study" in r["source"]:
            acc.setdefault((r["label"], r["kind"]), {}).setdefault(r["walker"], []).append(r["ratio"])
    return {k: {w: float(np.mean(v)) for w, v in ws.items()} for k, ws in acc.items()}


def _bootstrap_means(row: dict, rng: np.random.Generator, resamples: int) -> np.ndarray:
    """``(resamples,)`` means of a cell's episode returns, each over a draw of them with replacement."""
    x = np.asarray(row["returns"], dtype=np.float64)
    return x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(axis=1)


def study_ratio_se(cell_rows: Sequence[dict], resamples: int = 500, seed: int = 0) -> dict[tuple[str, str], float]:
    """``{(label, kind): bootstrap standard error of the walkers' average study ratio}``, the spread the
    finite number of episodes per cell leaves in the Table 3 figure: each resample redraws every cell's
    episode returns with replacement (the unperturbed cell included) and recomputes the average over
    walkers of the mean ratio over the study's levels. Walkers whose unperturbed return is not positive
    are left out, as in :func:`study_ratios`. Each (checkpoint, kind) draws from its own generator,
    seeded by ``seed``, its label and the kind, so its figure does not change with the other sweeps
    beside it."""
    models = {r["checkpoint"]: r["model"] for r in cell_rows}
    labels = checkpoint_labels(list(models.items()))
    by = {_place(r): r for r in cell_rows}

    out: dict[tuple[str, str], float] = {}
    for ckpt in sorted(models):
        for kind in KINDS:
            key = f"{_label(ckpt, models[ckpt])}/{kind}"  # "model (run)/kind": the same whatever else is swept
            rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
            per_walker = []
            for walker in sorted({r["walker"] for r in cell_rows if r["checkpoint"] == ckpt}):
                base = by.get((ckpt, walker, 1.0, 1.0, None))
                levels = study_levels(walker, kind)
                cells = [by.get((ckpt, walker, *perturbation(walker, kind, f))) for f in levels]
                if base is None or base["mean"] <= 0 or not levels or any(c is None for c in cells):
                    continue
                b = np.maximum(_bootstrap_means(base, rng, resamples), 1e-9)
                per_walker.append(np.mean([_bootstrap_means(c, rng, resamples) / b for c in cells], axis=0))
            if per_walker:
                out[(labels[ckpt], kind)] = float(np.std(np.mean(per_walker, axis=0), ddof=1))
    return out


def summary_markdown(
    rows: Sequence[dict],
    episodes: int,
    seed: int,
    max_steps: int | None = None,
    se: dict[tuple[str, str], float] | None = None,
) -> str:
    """The paper's form: perturbed ÷ original return, averaged over the study's five levels, per walker and on
    average; ``se`` (:func:`study_ratio_se`) adds each average's bootstrap standard error."""
    table = study_ratios(rows)
    walkers = sorted({r["walker"] for r in rows})
    lines = [
        "# Robustness sweep",
        "",
        f"Perturbed ÷ unperturbed mean return, averaged over the original study's five levels per walker "
        f"({episodes} deterministic episodes per cell, seeds {seed}..{seed + episodes - 1}). "
        "*mass* scales the density of the parts the study changed (the whole Hopper and HalfHumanoid, the "
        "torso of Horse, Wolf and Ostrich), *strength* every actuator's gear, and *body_mass* the whole "
        "body's mass, a harsher test than the study's on Horse, Wolf and Ostrich. `results.csv` has every "
        "factor, including the symmetric grid; `robustness.png` plots them.",
        "",
    ]
    if max_steps is not None:
        lines += [f"**Episodes cut at {max_steps} steps** (`--max-steps`): a quick look, not the study's measure.", ""]
    for kind in KINDS:
        lines += [f"## {KIND_TITLES[kind]}", "", "| model | " + " | ".join(walkers) + " | average |",
                  "|---" * (len(walkers) + 2) + "|"]  # fmt: skip
        for (label, k), ws in sorted(table.items()):
            if k != kind:
                continue
            vals = [ws.get(w, math.nan) for w in walkers]
            avg = float(np.nanmean(vals)) if any(not math.isnan(v) for v in vals) else math.nan
            err = f" ± {100 * se[(label, k)]:.1f}" if se and (label, k) in se else ""
            lines.append(f"| {label} | " + " | ".join(_pct(v) for v in vals) + f" | {_pct(avg)}{err} |")
        if kind in PAPER_TABLE3["mlp"]:
            paper = ", ".join(f"{m} {_pct(v[kind])}" for m, v in PAPER_TABLE3.items())
            subset = "" if set(walkers) >= set(_STUDY_RAW) else f"; this table averages {', '.join(walkers)} alone"
            lines += ["", f"NerveNet paper, Table 3 ({kind}, average over five walkers{subset}): {paper}.", ""]
        else:
            lines += ["", "The paper has no whole-body figure.", ""]
        if se:
            lines[-1:-1] = ["", "± : the bootstrap standard error of the average over the episodes per cell "
                            "(every cell's episodes redrawn 500 times), in percentage points.", ""]  # fmt: skip
    lines += ["Levels (factor of the original value):", ""]
    for w in walkers:
        lv = STUDY_LEVELS.get(w)
        if lv:
            where = " of the torso" if w in STUDY_MASS_BODIES else ""
            lines.append(
                f"- {w}: mass{where} {', '.join(f'{f:g}' for f in lv['mass'])}; "
                f"strength {', '.join(f'{f:g}' for f in lv['strength'])}"
            )
    lines.append("")
    nan = sorted({(r["label"], r["walker"]) for r in rows if math.isnan(r["ratio"])})
    if nan:
        lines += [
            "Ratios left empty (unperturbed return not positive): " + ", ".join(f"{a} on {b}" for a, b in nan),
            "",
        ]
    return "\n".join(lines)


def _pct(v: float) -> str:
    return "–" if v is None or math.isnan(v) else f"{100 * v:.1f}%"


# ---------------------------------------------------------------------- plot
def plot_sweep(rows: Sequence[dict], path: Path) -> None:
    """Ratio against factor: a row per kind swept, a panel per walker, a line per checkpoint.
    Filled markers are the study's levels, open ones the symmetric grid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    walkers = sorted({r["walker"] for r in rows})
    labels = sorted({r["label"] for r in rows})
    kinds = [k for k in KINDS if any(r["kind"] == k and r["factor"] != 1.0 for r in rows)] or list(KINDS)
    fig, axes = plt.subplots(
        len(kinds), len(walkers), figsize=(3.2 * len(walkers), 2.8 * len(kinds)), squeeze=False, sharey=True
    )
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, kind in enumerate(kinds):
        for j, w in enumerate(walkers):
            ax = axes[i][j]
            ax.axhline(1.0, color="0.7", lw=0.8)
            ax.axvline(1.0, color="0.85", lw=0.8)
            for n, label in enumerate(labels):
                pts = sorted((r["factor"], r["ratio"], r["source"]) for r in rows
                             if r["label"] == label and r["walker"] == w and r["kind"] == kind)  # fmt: skip
                if not pts:
                    continue
                c = colors[n % len(colors)]
                ax.plot([p[0] for p in pts], [p[1] for p in pts], "-", color=c, lw=1.2)
                st = [p for p in pts if "study" in p[2]]
                gr = [p for p in pts if "study" not in p[2]]
                ax.plot([p[0] for p in st], [p[1] for p in st], "o", color=c, ms=5)
                ax.plot([p[0] for p in gr], [p[1] for p in gr], "o", mfc="white", color=c, ms=5)
            ax.set_title(f"{w}: {KIND_TITLES[kind]}", fontsize=10)
            ax.set_xlabel(f"{kind} factor")
            if j == 0:
                ax.set_ylabel("return ÷ unperturbed")
            ax.grid(alpha=0.3)
    # One entry per checkpoint, whichever panels it has points in.
    handles = [Line2D([], [], color=colors[n % len(colors)], lw=1.2, label=label) for n, label in enumerate(labels)]
    fig.legend(handles=handles, loc="upper center", ncol=max(1, len(labels)), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=110)
    plt.close(fig)
