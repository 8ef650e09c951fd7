#!/usr/bin/env python
"""The size and disability transfer study (NerveNet §4.2, issue 20, docs/TRANSFER.md), one command:

    python tools/transfer.py reproduce [--jobs 2] [--episodes 100]     # everything below, in order, resumable

or step by step:

    python tools/campaign.py run configs/campaigns/transfer.yaml --jobs 2           # sources + from-scratch runs
    python tools/transfer.py prepare                                                # MLPP/MLPAA starting points
    python tools/campaign.py run configs/campaigns/transfer_finetune.yaml --jobs 2  # fine-tuning runs
    python tools/transfer.py zero-shot [--episodes 100] [--method random]           # the zero-shot table
    python tools/transfer.py curves                                                 # fine-tuning curves + summary

and the pieces on their own:

    python tools/transfer.py xml Centipede-8 [--out FILE]          # a generated body's MJCF
    python tools/transfer.py convert --checkpoint RUN --method mlpaa --body Centipede-8 --out DIR
    python tools/transfer.py pca --checkpoint RUN --bodies Centipede-6 Centipede-8 --out docs/transfer_pca.png
    python tools/transfer.py falls --checkpoint RUN --body Centipede-8 [--episodes 5]   # why episodes end

``zero-shot`` evaluates every method on every target (Centipede 8, 10, 12, 20, 40, CpCentipede 8, 10
from the Centipede-6 runs; Snake 4, 5, 6 from the Snake-3 runs), ``--episodes`` deterministic episodes
per cell (Random: uniform actions), and each source policy on its own body; each cell is appended to
``<results>/zero_shot/cells.jsonl`` as it finishes, so a rerun continues where it stopped, and
``table.md`` is rewritten in the paper's form beside the paper's figures.

Run with the study's settings (100 episodes per cell; the fine-tuning summary's return thresholds
:data:`THRESHOLDS`), the commands give the committed files back. Other settings write beside them
(``cells-<N>ep.jsonl`` and ``table-<N>ep.md``; ``summary-thresholds-<R...>.md``) and say so, so a quick
trial never changes the committed study.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

RESULTS = Path("results/transfer")
STUDY_EPISODES = 100  # deterministic episodes per zero-shot cell, as the paper
# The returns whose first step the fine-tuning summary gives for every run (docs/TRANSFER.md reads them):
# the Snake-4 from-scratch NerveNet's final return (about 380), the pilot's thresholds, Centipede-8's.
THRESHOLDS = (200.0, 380.0, 400.0, 800.0)
CAMPAIGNS = ("configs/campaigns/transfer.yaml", "configs/campaigns/transfer_finetune.yaml")
FAMILIES = {  # source body, its run-name prefix, the zero-shot targets, the fine-tuning body and its prefix
    "Centipede": ("Centipede-6", "c6", ["Centipede-8", "Centipede-10", "Centipede-12", "Centipede-20", "Centipede-40",
                                        "CpCentipede-8", "CpCentipede-10"], "Centipede-8", "c8"),
    "Snake": ("Snake-3", "s3", ["Snake-4", "Snake-5", "Snake-6"], "Snake-4", "s4"),
}  # fmt: skip
METHODS = ("random", "mlpaa", "mlpp", "treenet", "nervenet")
# Variants beside the paper's columns, evaluated only when named (``--method``): NerveNet and TreeNet with
# the original's node embedding of each joint's kind (runs ``<prefix>-nervenet-roles``, ``-treenet-roles``),
# and NerveNet with that embedding and each joint's contact forces, the original's node input in full
# (``<prefix>-nervenet-contacts``); the transformer (``<prefix>-transformer``, and with the embedding
# ``<prefix>-transformer-roles``: configs/campaigns/transfer_transformer.yaml).
VARIANTS = ("nervenet_roles", "treenet_roles", "nervenet_contacts", "transformer_roles", "transformer")
# The method whose cells fill each of the paper's columns, per family. On the Centipedes the graph models
# carry the joint-role embedding: the pilot c6-nervenet-roles passed the rule written before its result
# (docs/TRANSFER.md), so NerveNet and TreeNet alike were trained with it; the runs without it stay beside.
ADOPTED = {"Centipede": {"treenet": "treenet_roles", "nervenet": "nervenet_roles"}, "Snake": {}}
LABELS = {
    "random": "Random",
    "mlpaa": "MLPAA",
    "mlpp": "MLPP",
    "treenet": "TreeNet",
    "nervenet": "NerveNet",
    "mlp": "MLP",
    "nervenet_roles": "NerveNet (roles)",
    "treenet_roles": "TreeNet (roles)",
    "nervenet_contacts": "NerveNet (roles + contacts)",
    "transformer_roles": "Transformer (roles)",
    "transformer": "Transformer",
}


def columns(family: str) -> list[tuple[str, str]]:
    """``(label, method)`` of a family's zero-shot table: the paper's five columns from the adopted
    methods, then every other graph-model variant of the family (shown once it has a cell)."""
    adopted = ADOPTED[family]
    main = [(LABELS[m], adopted.get(m, m)) for m in METHODS]
    used = {m for _, m in main}
    rest = [m for m in ("treenet", "nervenet", *VARIANTS) if m not in used]
    return main + [(LABELS[m] + (" without the embedding" if m in adopted else ""), m) for m in rest]


# The paper's zero-shot average reward over 100 episodes (its Table 1 / figure, quoted in issue 20).
PAPER = {
    ("Centipede-6", "Centipede-8"): (-45.8, 21.1, -191.4, 320.8, 1674.9),
    ("Centipede-6", "Centipede-10"): (-44.3, -42.4, -193.2, 44.7, 940.5),
    ("Centipede-6", "Centipede-20"): (-72.4, 10.0, -351.4, -233.6, 198.5),
    ("Centipede-6", "CpCentipede-8"): (-25.4, 36.5, -141.9, 398.9, 523.6),
    ("Snake-3", "Snake-4"): (3.86, -30.19, -12.36, -21.82, 325.48),
    ("Snake-3", "Snake-6"): (7.6, 32.2, -19.67, -42.46, 282.43),
}
PAPER_PRETRAINED = {"Centipede-6": {"mlp": "2793.0 ± 1005.2", "nervenet": "2507.1 ± 738.4"}}


# ---------------------------------------------------------------------- cells
def cell_key(cell: dict) -> tuple:
    return cell["source"], cell["target"], cell["method"], cell["episodes"]


def read_cells(path: Path) -> list[dict]:
    """The finished cells of ``cells.jsonl``; a line torn by a kill is skipped."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def source_run(results: Path, prefix: str, method: str) -> Path:
    """The trained run a method's cells come from (MLPP and MLPAA convert the source MLP)."""
    return results / f"{prefix}-{'mlp' if method in ('mlp', 'mlpp', 'mlpaa') else method.replace('_', '-')}"


def run_cell(results: Path, source: str, prefix: str, target: str, method: str, episodes: int) -> dict:
    """Evaluate one method on one target body: ``episodes`` deterministic episodes from seeds 0…"""
    from mtnerve.checkpoint import restore_policy
    from mtnerve.envs import env_id
    from mtnerve.evaluate import evaluate
    from mtnerve.inference import LoadedPolicy, load_policy
    from mtnerve.transfer import evaluate_random, transfer_state

    gym_id = env_id(target)
    if method == "random":
        r, ckpt, step = evaluate_random(gym_id, episodes=episodes, seed=0), "", 0
    else:
        run = source_run(results, prefix, method)
        if method in ("mlpp", "mlpaa"):
            state = transfer_state(run, target, method)
            policy, norm, cfg = restore_policy(state)
            loaded = LoadedPolicy(policy, norm, cfg, path=f"{method} of {state['transfer']['source']}",
                                  global_step=state["transfer"]["source_step"])  # fmt: skip
        else:
            loaded = load_policy(run)
        r = evaluate(loaded, env_id=gym_id, episodes=episodes, seed=0)
        ckpt, step = loaded.path, loaded.global_step
    return {"source": source, "target": target, "method": method, "episodes": episodes,
            "mean_return": r.mean_return, "std_return": r.std_return, "mean_distance": r.mean_distance,
            "std_distance": r.std_distance, "mean_length": r.mean_length, "checkpoint": ckpt, "step": step}  # fmt: skip


def zero_shot(results: Path, episodes: int, families: list[str], methods: list[str] | None = None) -> Path:
    """Every cell of the study not yet in ``cells.jsonl`` (of ``methods`` alone, if given: Random needs
    no trained run), then the table; returns the table's path. A method whose source run has not
    finished is skipped, so that no cell is ever taken from a policy still training (a cell once
    written is never recomputed)."""
    import torch

    torch.set_num_threads(1)  # one observation per forward: more threads only contend
    out = results / "zero_shot"
    out.mkdir(parents=True, exist_ok=True)
    cells_path = out / f"cells{_episodes_tag(episodes)}.jsonl"
    if _episodes_tag(episodes):
        print(f"--episodes {episodes} is not the study's {STUDY_EPISODES}: its cells go to {cells_path} and its "
              f"table beside it; the study's cells.jsonl and table.md are left as they are", flush=True)  # fmt: skip
    done = {cell_key(c) for c in read_cells(cells_path)}
    for family in families:
        source, prefix, targets, _, _ = FAMILIES[family]
        named = (v for v in VARIANTS if methods and v in methods)
        graph = tuple(dict.fromkeys(("treenet", "nervenet", *ADOPTED[family].values(), *named)))
        todo = [(source, m) for m in ("random", "mlp", *graph)] + [
            (t, m) for t in targets for m in (*METHODS, *graph[2:])
        ]
        waiting = set()
        for target, method in todo:
            if (source, target, method, episodes) in done or (methods and method not in methods):
                continue
            run = source_run(results, prefix, method)
            if method != "random" and not finished(run):
                waiting.add(run)
                continue
            cell = run_cell(results, source, prefix, target, method, episodes)
            with open(cells_path, "a") as f:
                f.write(json.dumps(cell) + "\n")
            print(f"{source} -> {target} {LABELS[method]:9s} {cell['mean_return']:9.1f} ± {cell['std_return']:.1f}  "
                  f"{cell['mean_distance']:.2f} m", flush=True)  # fmt: skip
        for run in sorted(waiting):
            print(f"{run} has not finished (no finished.json): its cells are left for a later run", flush=True)
    return write_table(out, episodes)


def _fmt(cell: dict | None) -> str:
    if cell is None:
        return "not yet run"
    return f"{cell['mean_return']:.1f} ± {cell['std_return']:.1f} ({cell['mean_distance']:.2f} m)"


def table_markdown(cells: list[dict], episodes: int) -> str:
    """The zero-shot tables in the paper's form, one per family (ours: mean ± std return and metres per
    episode; the paper's figure in brackets under its five columns), each with the pretrained returns on
    the source body; a variant without any cell is left out, a missing cell reads "not yet run"."""
    got = {(c["source"], c["target"], c["method"]): c for c in cells if c["episodes"] == episodes}
    lines = [f"Zero-shot: mean ± std return over {episodes} deterministic episodes (metres per episode); "
             "[the paper's figure]."]  # fmt: skip
    for family, (source, _, targets, _, _) in FAMILIES.items():
        cols = [(label, m) for i, (label, m) in enumerate(columns(family))
                if i < len(METHODS) or any(k[0] == source and k[2] == m for k in got)]  # fmt: skip
        lines += ["", f"**{family}** (from {source})", "",
                  "| task | " + " | ".join(label for label, _ in cols) + " |", "|---|" + "---|" * len(cols)]  # fmt: skip
        for target in targets:
            paper = PAPER.get((source, target))
            row = [_fmt(got.get((source, target, m))) + (f" [{paper[i]}]" if paper and i < len(METHODS) else "")
                   for i, (_, m) in enumerate(cols)]  # fmt: skip
            lines.append(f"| {source} → {target} | " + " | ".join(row) + " |")
        own = [("MLP", "mlp") if m == "mlpaa" else (label, m) for label, m in cols if m != "mlpp"]
        paper = PAPER_PRETRAINED.get(source, {})
        row = []
        for i, (_, m) in enumerate(own):  # the paper's figure under its own four columns (by model)
            figure = paper.get(m.split("_")[0]) if i < len(METHODS) - 1 else None
            row.append(_fmt(got.get((source, source, m))) + (f" [{figure}]" if figure else ""))
        lines += ["", "| pretrained, on the source body | " + " | ".join(label for label, _ in own) + " |",
                  "|---|" + "---|" * len(own), f"| {source} | " + " | ".join(row) + " |"]  # fmt: skip
    return "\n".join(lines) + "\n"


def _episodes_tag(episodes: int) -> str:
    """The suffix of the zero-shot files of ``episodes`` per cell: none for the study's own count."""
    return "" if episodes == STUDY_EPISODES else f"-{episodes}ep"


def write_table(out: Path, episodes: int) -> Path:
    path = out / f"table{_episodes_tag(episodes)}.md"
    path.write_text(table_markdown(read_cells(out / f"cells{_episodes_tag(episodes)}.jsonl"), episodes))
    print(f"wrote {path}")
    return path


# ---------------------------------------------------------------------- fine-tuning
def finished(run: Path) -> bool:
    return (run / "finished.json").is_file()


def prepare(results: Path, force: bool = False) -> list[Path]:
    """The MLPP and MLPAA starting points of the fine-tuning runs, from the finished source MLPs."""
    from mtnerve.transfer import transfer_checkpoint

    written = []
    for source, prefix, _, body, ft_prefix in FAMILIES.values():
        run = results / f"{prefix}-mlp"
        if not finished(run) and not force:
            raise SystemExit(f"{run} has not finished (no finished.json): run configs/campaigns/transfer.yaml first "
                             "(--force converts its newest checkpoint anyway)")  # fmt: skip
        for method in ("mlpp", "mlpaa"):
            out = results / "init" / f"{ft_prefix}-{method}"
            if (out / "checkpoints").is_dir() and not force:
                continue
            written.append(transfer_checkpoint(run, body, method, out))
            print(f"{method}: {source} -> {body}: {written[-1]}")
    return written


def metrics(run: Path, body: str) -> list[tuple[int, float, float]]:
    """``(global_step, return/<body>, distance/<body>)`` rows of a run's metrics.jsonl (distance NaN if absent)."""
    rows = []
    path = run / "metrics.jsonl"
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get(f"return/{body}") is not None:
            d = row.get(f"distance/{body}")
            rows.append((int(row["global_step"]), float(row[f"return/{body}"]), math.nan if d is None else float(d)))
    return rows


WINDOW = 10  # logged rows per mean: a final return, and the trailing mean that must reach it


def trailing_means(values: list[float], window: int = WINDOW) -> list[float]:
    """The mean of each value and the ``window - 1`` before it (fewer at the start)."""
    return [sum(values[max(0, k - window + 1) : k + 1]) / len(values[max(0, k - window + 1) : k + 1])
            for k in range(len(values))]  # fmt: skip


def reach_step(rows: list[tuple[int, float, float]], goal: float) -> int | None:
    """The first logged step at which a run's trailing mean return (:data:`WINDOW` rows) reaches ``goal``."""
    means = trailing_means([r for _, r, _ in rows])
    return next((step for (step, _, _), m in zip(rows, means) if m >= goal), None)


# Fine-tuning settings: the suffix of the runs fine-tuned with each (configs/campaigns/transfer_finetune.yaml):
# the project's PPO settings, and the Snake-4 pilot's value warm-up + adaptive lr / + lr 3e-5 / + a fresh
# log std (docs/TRANSFER.md).
SETTINGS = ("", "-kla", "-lowlr", "-std")


def _curve_row(run: Path, body: str, scratch_run: Path, thresholds: tuple[float, ...] = ()) -> str:
    """One run's row of the fine-tuning summary (see :func:`curves`)."""
    rows = metrics(run, body)
    scratch = metrics(scratch_run, body) if finished(scratch_run) else []
    if not rows:
        return f"| {body} | {run.name} | not yet run | | | | |" + " |" * len(thresholds)
    final = sum(r for _, r, _ in rows[-WINDOW:]) / len(rows[-WINDOW:])
    dist = sum(d for _, _, d in rows[-WINDOW:]) / len(rows[-WINDOW:])
    reach, share = "—", "—"
    if "-ft-" in run.name:
        reach = "from-scratch run not finished"
        if scratch:
            goal = sum(r for _, r, _ in scratch[-WINDOW:]) / len(scratch[-WINDOW:])
            hit = reach_step(rows, goal)
            reach = f"{hit} (goal {goal:.1f})" if hit is not None else f"not reached (goal {goal:.1f})"
            share = f"{hit / scratch[-1][0]:.3f}" if hit is not None else "—"
    at = [reach_step(rows, goal) for goal in thresholds]
    extra = "".join(f" {'not reached' if s is None else s} |" for s in at)
    return f"| {body} | {run.name} | {final:.1f} | {dist:.2f} | {reach} | {share} | {rows[-1][0]} |" + extra


def curves(results: Path, plot: bool = True, thresholds: tuple[float, ...] = THRESHOLDS) -> Path:
    """Fine-tuning vs from scratch, as a Markdown table and the curves (tools/plot_runs.py) as PNGs beside it.

    Each run's final return and distance are the means of its last :data:`WINDOW` logged rows; a
    fine-tuned run reaches the from-scratch run's final return (of the same model family: NerveNet's
    for NerveNet, the MLP's for MLPAA and MLPP) at the first step where its own trailing mean of
    :data:`WINDOW` rows does, given also as a fraction of the from-scratch run's steps (the issue's
    target for NerveNet: under one half). Each of ``thresholds`` adds a column: the first step at which
    the run's trailing mean reaches that return: the study's :data:`THRESHOLDS` write ``summary.md``,
    others ``summary-thresholds-<R...>.md`` beside it."""
    out = results / "finetune"
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"| body | run | final return (last {WINDOW} rows) | final distance (m per episode) | "
             "steps to the from-scratch final return | ÷ the from-scratch run's steps | total steps |"
             + "".join(f" steps to {g:g} |" for g in thresholds),
             "|---|---|---|---|---|---|---|" + "---|" * len(thresholds)]  # fmt: skip
    for _, _, _, body, prefix in FAMILIES.values():
        scratch_runs = [results / f"{prefix}-scratch-{m}" for m in ("nervenet", "mlp")]
        for setting in SETTINGS:
            runs = [results / f"{prefix}-ft-{m}{setting}" for m in ("nervenet", "mlpaa", "mlpp")]
            if setting and not any(r.is_dir() for r in runs):
                continue  # a pilot setting this body was not fine-tuned with
            for run in runs + (scratch_runs if not setting else []):
                lines.append(
                    _curve_row(
                        run,
                        body,
                        results / f"{prefix}-scratch-{'nervenet' if 'nervenet' in run.name else 'mlp'}",
                        thresholds,
                    )
                )
            existing = [str(r) for r in runs + scratch_runs if (r / "metrics.jsonl").is_file()]
            if plot and existing:
                png = out / f"{prefix}{setting}.png"
                subprocess.run(
                    [sys.executable, str(REPO / "tools" / "plot_runs.py"), *existing, "--out", str(png)], check=False
                )
    path = out / "summary.md"
    if tuple(thresholds) != THRESHOLDS:
        path = out / f"summary-thresholds-{'-'.join(f'{g:g}' for g in thresholds) or 'none'}.md"
        print(f"thresholds {list(thresholds)} are not the study's {list(THRESHOLDS)}: the summary goes to {path}; "
              "the study's summary.md is left as it is")  # fmt: skip
    path.write_text("\n".join(lines) + "\n")
    print(f"wrote {path}")
    return path


def reproduce(results: Path, jobs: int, episodes: int) -> int:
    """Both campaigns, the MLPP/MLPAA conversion between them, the zero-shot table and the curves."""
    import yaml

    for name in CAMPAIGNS:
        trains_into = REPO / yaml.safe_load((REPO / name).read_text())["results_dir"]
        if trains_into.resolve() != results.resolve():
            print(f"tools/transfer.py reproduce: error: --results {results}: the campaigns train into {trains_into} "
                  f"({name}'s results_dir, which their fine-tuning runs' init_from names too); reproduce there, or "
                  "run zero-shot, prepare and curves with --results on runs of your own", file=sys.stderr)  # fmt: skip
            return 2
    campaign = [sys.executable, str(REPO / "tools" / "campaign.py"), "run"]
    for step in (["configs/campaigns/transfer.yaml"], None, ["configs/campaigns/transfer_finetune.yaml"]):
        if step is None:
            prepare(results)
            continue
        rc = subprocess.run([*campaign, *step, "--jobs", str(jobs)], cwd=REPO).returncode
        if rc != 0:
            print(f"tools/transfer.py: campaign {step[0]} stopped (exit {rc}); rerun to continue", file=sys.stderr)
            return rc
    zero_shot(results, episodes, list(FAMILIES))
    curves(results)
    return 0


# ---------------------------------------------------------------------- the joint states' PCA
def joint_role(name: str) -> str:
    """A joint's role for the PCA picture, from its name: ``hip``, ``ankle`` or ``body`` (a torso or snake joint)."""
    return "hip" if "hip" in name else "ankle" if "ankle" in name else "body"


def episode_joint_states(policy, body: str, steps: int, seed: int) -> tuple[np.ndarray, list[str], float]:
    """One deterministic episode of ``policy`` on ``body``: every step's joint states ``(T, J, d)``, the
    joints' names and the distance travelled."""
    import gymnasium as gym

    from mtnerve.envs import env_id

    env = gym.make(env_id(body))
    morph = env.unwrapped.morphology
    obs, info = env.reset(seed=seed)
    states, distance = [], 0.0
    for _ in range(steps):
        states.append(policy.joint_states(obs[None], morph)[0])
        obs, _, terminated, truncated, info = env.step(policy.act(obs, morph))
        distance = float(info.get("distance", distance))
        if terminated or truncated:
            break
    env.close()
    names = [n.name for n in morph.nodes if n.type == "joint"]
    return np.stack(states), names, distance


def joint_pca(checkpoint: Path, bodies: list[str], out: Path, steps: int = 1000, seed: int = 0) -> Path:
    """The paper's picture of a graph policy's joint states: every joint's final propagation state at
    every step of one deterministic episode on each body, projected on the two principal components of
    all of them together (one projection, so the bodies' clouds are comparable), coloured by role."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mtnerve.inference import load_policy

    policy = load_policy(checkpoint)
    runs = [episode_joint_states(policy, b, steps, seed) for b in bodies]
    flat = np.concatenate([s.reshape(-1, s.shape[-1]) for s, _, _ in runs])
    mean = flat.mean(axis=0)
    _, sv, vt = np.linalg.svd(flat - mean, full_matrices=False)
    explained = sv**2 / (sv**2).sum()
    fig, axes = plt.subplots(1, len(bodies), figsize=(4.2 * len(bodies), 4), sharex=True, sharey=True, squeeze=False)
    colours = {"hip": "C0", "ankle": "C1", "body": "C2"}
    for ax, body, (states, names, distance) in zip(axes[0], bodies, runs):
        xy = (states - mean) @ vt[:2].T  # (T, J, 2)
        for role, colour in colours.items():
            cols = [j for j, n in enumerate(names) if joint_role(n) == role]
            if cols:
                pts = xy[:, cols].reshape(-1, 2)
                ax.scatter(pts[:, 0], pts[:, 1], s=2, alpha=0.3, color=colour, label=f"{role} ({len(cols)})")
        ax.set_title(f"{body}: {len(states)} steps, {distance:.1f} m")
        ax.set_xlabel(f"PC 1 ({100 * explained[0]:.0f}%)")
        ax.grid(alpha=0.3)
        ax.legend(markerscale=5, fontsize=8)
    axes[0][0].set_ylabel(f"PC 2 ({100 * explained[1]:.0f}%)")
    fig.suptitle(f"final joint states of {checkpoint}, one deterministic episode per body (seed {seed})", fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


# ---------------------------------------------------------------------- why episodes end
def episode_falls(checkpoint: Path, body: str, episodes: int = 5, seed: int = 0) -> list[dict]:
    """Deterministic episodes of a checkpoint on a Centipede: per episode its length and distance, what
    ended it (the torso that left its height band, a sideways fold of the chain, or the time limit),
    each torso's mean height and each body-pitch hinge's mean angle (degrees) over the episode."""
    from mtnerve.evaluate import make_eval_env
    from mtnerve.inference import load_policy

    policy = load_policy(checkpoint)
    env = make_eval_env(policy, f"mtnerve/{body}-v0")
    u = env.unwrapped
    rule = u.termination
    if not rule.body_z_range:
        env.close()
        raise ValueError(f"{body}: falls reads a Centipede's torso height bands; this body has none")
    torsos = list(rule.body_z_range)
    ids = [u.model.body(t).id for t in torsos]
    pitches = [n for n in (u.model.joint(j).name for j in range(u.model.njnt)) if n.startswith("body_pitch")]
    pitch_q = [u.model.joint(n).qposadr[0] for n in pitches]
    low, high = env.action_space.low, env.action_space.high
    out = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            heights, angles, n, info, terminated = [], [], 0, {"distance": 0.0}, False
            while True:
                obs, _, terminated, truncated, info = env.step(policy.act(obs, u.morphology, low=low, high=high))
                n += 1
                heights.append(u.data.xpos[ids, 2].copy())
                angles.append(np.degrees(u.data.qpos[pitch_q]))
                if terminated or truncated:
                    break
            z = heights[-1]
            cause = "time limit"
            if terminated:
                out_of_band = [
                    t for t, h in zip(torsos, z) if not rule.body_z_range[t][0] < h < rule.body_z_range[t][1]
                ]
                cause = (
                    f"{out_of_band[0]} height {z[torsos.index(out_of_band[0])]:.2f} m" if out_of_band else "side fold"
                )
            out.append({"seed": seed + i, "length": n, "distance": float(info["distance"]), "cause": cause,
                        "mean_z": dict(zip(torsos, np.mean(heights, 0).round(3).tolist())),
                        "mean_pitch_deg": dict(zip(pitches, np.mean(angles, 0).round(1).tolist()))})  # fmt: skip
    finally:
        env.close()
    return out


# ---------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tools/transfer.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("xml", help="print (or write) a generated body's MJCF")
    p.add_argument("body", help="e.g. Centipede-8, CpCentipede-8, Snake-4")
    p.add_argument("--out", type=Path)
    p = sub.add_parser("convert", help="an MLP checkpoint -> an MLPP/MLPAA checkpoint of another body")
    p.add_argument("--checkpoint", required=True, type=Path, help="a run dir or checkpoint of model.kind=mlp")
    p.add_argument("--method", required=True, choices=("mlpp", "mlpaa"))
    p.add_argument("--body", required=True, help="the target body, e.g. Centipede-8")
    p.add_argument("--source-body", help="the checkpoint's task to start from (default: its first)")
    p.add_argument("--seed", type=int, default=0, help="seed of MLPP's fresh input layer")
    p.add_argument("--out", required=True, type=Path, help="run dir to write (checkpoints/ckpt_0000000.pt)")
    p = sub.add_parser("pca", help="PCA picture of a graph policy's joint states on several bodies")
    p.add_argument("--checkpoint", required=True, type=Path, help="a graph model's run dir or checkpoint")
    p.add_argument("--bodies", required=True, nargs="+", help="e.g. Centipede-6 Centipede-8")
    p.add_argument("--steps", type=int, default=1000, help="at most this many steps per episode (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path, help="PNG to write")
    p = sub.add_parser("falls", help="why a policy's episodes end on a Centipede, torso by torso")
    p.add_argument("--checkpoint", required=True, type=Path, help="a run dir or checkpoint")
    p.add_argument("--body", required=True, help="e.g. Centipede-8")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    for name, text in (("prepare", "write the MLPP/MLPAA starting points of the fine-tuning runs"),
                       ("zero-shot", "evaluate every method on every target body"),
                       ("curves", "fine-tuning vs from-scratch summary and plots"),
                       ("reproduce", "the whole study: campaigns, prepare, zero-shot, curves")):  # fmt: skip
        p = sub.add_parser(name, help=text)
        p.add_argument("--results", type=Path, default=RESULTS, help=f"the campaigns' results_dir (default {RESULTS})")
        if name in ("zero-shot", "reproduce"):
            p.add_argument("--episodes", type=int, default=STUDY_EPISODES,
                           help=f"episodes per cell (default {STUDY_EPISODES}, as the paper; another count writes "
                                "cells-<N>ep.jsonl and table-<N>ep.md)")  # fmt: skip
        if name == "zero-shot":
            p.add_argument("--family", choices=list(FAMILIES), action="append", help="only this family (repeatable)")
            p.add_argument("--method", choices=[*METHODS, "mlp", *VARIANTS], action="append",
                           help="only this method's cells (repeatable; mlp: the source MLP on its own body; "
                                "nervenet_roles, nervenet_contacts: the <prefix>-nervenet-roles / -contacts "
                                "runs, only when named)")  # fmt: skip
        if name == "curves":
            p.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS), metavar="R",
                           help="a column per return R: the first step whose trailing mean reaches it (default: the "
                                f"study's {' '.join(f'{g:g}' for g in THRESHOLDS)}; others write "
                                "summary-thresholds-<R...>.md)")  # fmt: skip
        if name == "reproduce":
            p.add_argument("--jobs", type=int, default=2, help="training runs at once (default 2)")
        if name == "prepare":
            p.add_argument("--force", action="store_true", help="convert even if the source run has not finished")
    args = parser.parse_args(argv)

    if args.command == "xml":
        from mtnerve.bodies import UnknownBodyError, body_spec

        try:
            text = body_spec(args.body).xml_path.read_text()  # a walker's file, or the generated one
        except UnknownBodyError as exc:
            parser.error(str(exc))
        if args.out is None:
            sys.stdout.write(text)
        else:
            args.out.write_text(text)
        return 0
    if args.command == "convert":
        from mtnerve.transfer import transfer_checkpoint

        path = transfer_checkpoint(
            args.checkpoint, args.body, args.method, args.out, source_body=args.source_body, seed=args.seed
        )
        print(path)
        return 0
    if args.command == "prepare":
        prepare(args.results, args.force)
        return 0
    if args.command == "pca":
        from mtnerve.inference import UnsupportedBodyError

        try:
            print(joint_pca(args.checkpoint, args.bodies, args.out, args.steps, args.seed))
        except UnsupportedBodyError as exc:
            parser.error(str(exc))
        return 0
    if args.command == "falls":
        from mtnerve.inference import UnsupportedBodyError

        if args.episodes < 1:
            parser.error("--episodes must be at least 1")
        try:
            rows = episode_falls(args.checkpoint, args.body, args.episodes, args.seed)
        except (UnsupportedBodyError, ValueError) as exc:
            parser.error(str(exc))
        for r in rows:
            z = " ".join(f"{v:.2f}" for v in r["mean_z"].values())
            pitch = " ".join(f"{v:+.0f}" for v in r["mean_pitch_deg"].values())
            print(f"seed {r['seed']}: {r['length']:4d} steps, {r['distance']:6.2f} m, ended by {r['cause']}; "
                  f"mean torso z (rear to front) {z}; mean body pitch deg {pitch}")  # fmt: skip
        front = next(iter(reversed(rows[0]["mean_z"])))
        share = sum(r["cause"].startswith(front + " ") for r in rows) / len(rows)
        print(f"front_torso_falls={share:.2f}")
        return 0
    if args.command == "zero-shot":
        if args.episodes < 1 or not math.isfinite(args.episodes):
            parser.error("--episodes must be at least 1")
        zero_shot(args.results, args.episodes, args.family or list(FAMILIES), args.method)
        return 0
    if args.command == "curves":
        curves(args.results, thresholds=tuple(args.thresholds))
        return 0
    return reproduce(args.results, args.jobs, args.episodes)


if __name__ == "__main__":
    sys.exit(main())
