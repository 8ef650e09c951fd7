"""The skills report of a DIAYN run (``mtnerve skills``): what each skill does, and whether the
discriminator tells it apart on episodes it never trained on.

    mtnerve skills --checkpoint RUN --env mtnerve/Walker-Hopper-v0 [--episodes 3] [--seed 0] --out DIR

Every skill runs ``episodes`` deterministic episodes (resets ``seed, seed + 1, …``, the same for every
skill). Per skill it gives the distance travelled, the mean forward velocity, the torso's mean height,
the episode length and the walker's task return, and the held-out accuracy of the run's discriminator:
per step (``argmax_z q(z | s_t)`` is the skill) and per episode (``argmax_z Σ_t log q(z | s_t)`` is). It
writes ``skills.csv``, ``torso_x.png`` (torso x against time, every skill on one figure) and
``skills.png`` (a filmstrip grid: a row per skill, frames along its first episode), and prints the
table; the last line is ``skill_accuracy=<per episode> distance_range=<max − min of the skills' mean
distances, m>``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mtnerve.checkpoint import load_checkpoint
from mtnerve.diayn.skills import XY, Discriminator, prior_columns, skill_features
from mtnerve.inference import LoadedPolicy, load_policy


@dataclass
class SkillEpisode:
    """One deterministic episode of one skill: per step ``t = 0 … T`` the torso's x and height, and per
    step ``t = 1 … T`` the discriminator's ``log q(· | s_t)`` ``(T, K)``."""

    skill: int
    seed: int
    ret: float
    x: np.ndarray
    height: np.ndarray
    log_q: np.ndarray
    dt: float

    @property
    def length(self) -> int:
        return len(self.log_q)

    @property
    def distance(self) -> float:
        return float(self.x[-1] - self.x[0])

    @property
    def velocity(self) -> float:
        return self.distance / (self.length * self.dt) if self.length else 0.0

    @property
    def step_hits(self) -> int:
        return int((self.log_q.argmax(1) == self.skill).sum())

    @property
    def episode_guess(self) -> int:
        return int(self.log_q.sum(0).argmax())


def discriminator_of(ckpt: dict, task: int, policy: LoadedPolicy) -> tuple[Discriminator, list[int] | None]:
    """The run's discriminator of training body ``task`` and its prior's observation columns."""
    cfg = policy.config
    if cfg.algo != "diayn" or ckpt.get("skills") is None:
        raise ValueError(f"{ckpt.get('path', 'checkpoint')}: not a DIAYN run (algo: {cfg.algo}); it has no skills")
    morph = policy.morphologies[task]
    columns = prior_columns(morph, cfg.diayn.prior)
    width = morph.obs_dim if columns is None else 2 if columns == XY else len(columns)
    every = Discriminator(width, cfg.diayn.skills, cfg.diayn.hidden)
    prefix = f"{task}."
    every.load_state_dict({k[len(prefix) :]: v for k, v in ckpt["skills"]["discriminators"].items()
                           if k.startswith(prefix)})  # fmt: skip
    return every.eval(), columns


def skill_episode(policy: LoadedPolicy, env, skill: int, seed: int, disc: Discriminator, columns,
                  max_steps: int | None = None, on_frame=None) -> SkillEpisode:  # fmt: skip
    """One deterministic episode of ``skill`` from ``env.reset(seed=seed)``."""
    u = env.unwrapped
    morph, low, high = u.morphology, env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=seed)
    xs, heights, states, xy, total = [u.torso_x()], [u.torso_height()], [], [], 0.0
    xy_cols = [morph.root_x_qpos, morph.root_x_qpos + 1] if columns == XY else None
    if on_frame is not None:
        on_frame(env, 0)
    while max_steps is None or len(states) < max_steps:
        obs, reward, terminated, truncated, _ = env.step(policy.act(obs, morph, True, low=low, high=high, skill=skill))
        total += float(reward)
        xs.append(u.torso_x())
        heights.append(u.torso_height())
        states.append(obs)
        if xy_cols is not None:
            xy.append(u.data.qpos[xy_cols].copy())
        if on_frame is not None:
            on_frame(env, len(states))
        if terminated or truncated:
            break
    with torch.no_grad():
        feats = torch.from_numpy(skill_features(np.stack(states), columns, np.stack(xy) if xy else None))
        log_q = torch.log_softmax(disc(feats), -1).numpy()
    return SkillEpisode(skill, seed, total, np.array(xs), np.array(heights), log_q, float(u.dt))


def report(checkpoint: str | Path, env_id: str, out: str | Path, episodes: int = 3, seed: int = 0,
           max_steps: int | None = None, pictures: bool = True, frames: int = 6) -> list[dict]:  # fmt: skip
    """Run every skill, write ``skills.csv`` (and the pictures) under ``out``; the table's rows."""
    from mtnerve.evaluate import make_eval_env

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = load_checkpoint(checkpoint)
    policy = load_policy(checkpoint)
    env = make_eval_env(policy, env_id, render_mode="rgb_array" if pictures else None, width=240, height=180)
    task = policy.task_of(env.unwrapped.morphology)
    if task is None:
        raise ValueError(f"{env_id}: not one of the run's bodies {[m.name for m in policy.morphologies]}")
    disc, columns = discriminator_of(ckpt, task, policy)
    strips: list[list[np.ndarray]] = []
    rows, runs = [], []
    for z in range(policy.skills):
        eps = []
        for e in range(episodes):
            shots: dict[int, np.ndarray] = {}

            def shoot(env, t, shots=shots):
                shots[t] = env.render()

            eps.append(skill_episode(policy, env, z, seed + e, disc, columns, max_steps,
                                     on_frame=shoot if pictures and e == 0 else None))  # fmt: skip
            if pictures and e == 0:
                ts = sorted(shots)
                picks = [ts[round(i * (len(ts) - 1) / max(frames - 1, 1))] for i in range(frames)]
                strips.append([shots[t] for t in picks])
        runs.append(eps)
        rows.append(_row(z, eps))
    env.close()
    _write_csv(out / "skills.csv", rows)
    if pictures:
        _plot_x(runs, out / "torso_x.png", env_id)
        _filmstrip(strips, out / "skills.png")
    return rows


def _row(z: int, eps: list[SkillEpisode]) -> dict:
    steps = sum(e.length for e in eps)
    return {
        "skill": z,
        "episodes": len(eps),
        "distance": float(np.mean([e.distance for e in eps])),
        "distance_std": float(np.std([e.distance for e in eps])),
        "velocity": float(np.mean([e.velocity for e in eps])),
        "height": float(np.mean(np.concatenate([e.height for e in eps]))),
        "length": float(np.mean([e.length for e in eps])),
        "return": float(np.mean([e.ret for e in eps])),
        "step_accuracy": sum(e.step_hits for e in eps) / steps if steps else math.nan,
        "episode_accuracy": sum(e.episode_guess == z for e in eps) / len(eps),
        "steps": steps,  # env steps this skill's episodes took: what picking a skill by them costs
    }


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _plot_x(runs: list[list[SkillEpisode]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    cmap = plt.get_cmap("tab20")
    for z, eps in enumerate(runs):
        e = eps[0]
        ax.plot(np.arange(len(e.x)) * e.dt, e.x - e.x[0], color=cmap(z % 20), lw=1.2, label=f"skill {z}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("torso x from the start (m)")
    ax.set_title(f"{title}: each skill's first episode")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _filmstrip(strips: list[list[np.ndarray]], path: Path) -> None:
    """A grid with a row per skill and its frames left to right, as one PNG."""
    import imageio.v2 as imageio

    rows = [np.concatenate(frames, axis=1) for frames in strips]
    imageio.imwrite(path, np.concatenate(rows, axis=0))


def table_text(rows: list[dict]) -> str:
    head = "skill  distance (m)  velocity (m/s)  height (m)  length  return   step acc  episode acc"
    lines = [head] + [
        f"{r['skill']:5d}  {r['distance']:8.2f} ± {r['distance_std']:<4.2f} {r['velocity']:8.3f}  {r['height']:11.3f}"
        f"  {r['length']:6.0f}  {r['return']:7.1f}  {r['step_accuracy']:8.3f}  {r['episode_accuracy']:11.3f}"
        for r in rows
    ]
    return "\n".join(lines)


def headline(rows: list[dict]) -> str:
    episodes = sum(r["episodes"] for r in rows)
    accuracy = sum(r["episode_accuracy"] * r["episodes"] for r in rows) / episodes
    spread = max(r["distance"] for r in rows) - min(r["distance"] for r in rows)
    return f"skill_accuracy={accuracy:.3f} distance_range={spread:.2f}"


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--checkpoint", required=True, type=Path, help="a DIAYN run dir or checkpoint")
    p.add_argument("--env", required=True, metavar="ID", help="one of the run's bodies, e.g. mtnerve/Walker-Hopper-v0")
    p.add_argument("--episodes", type=int, default=3, help="deterministic episodes per skill (default 3)")
    p.add_argument("--seed", type=int, default=0, help="episode e resets with seed S+e, for every skill (default 0)")
    p.add_argument("--max-steps", type=int, help="cut episodes after this many steps (default: the env's limit)")
    p.add_argument("--out", required=True, type=Path, help="directory for skills.csv, torso_x.png, skills.png")
    p.add_argument("--no-pictures", action="store_true", help="only skills.csv and the table")
    return p


def run_skills(args: argparse.Namespace) -> int:
    """``mtnerve skills``: 0, or 2 with one ``mtnerve skills: error: …`` line for a run or env it cannot use."""
    from mtnerve.checkpoint import CheckpointError
    from mtnerve.config import ConfigError
    from mtnerve.evaluate import EvalError

    if args.episodes < 1:
        print("mtnerve skills: error: --episodes must be at least 1", file=sys.stderr)
        return 2
    try:
        rows = report(args.checkpoint, args.env, args.out, args.episodes, args.seed, args.max_steps,
                      pictures=not args.no_pictures)  # fmt: skip
    except (CheckpointError, ConfigError, EvalError, ValueError) as exc:
        print(f"mtnerve skills: error: {exc}", file=sys.stderr)
        return 2
    print(table_text(rows))
    best = max(rows, key=lambda r: r["return"])
    print(f"best task return: skill {best['skill']} ({best['return']:.1f}), picked with "
          f"{sum(r['steps'] for r in rows)} env steps over every skill's episodes")  # fmt: skip
    print(f"wrote {args.out / 'skills.csv'}" + ("" if args.no_pictures else ", torso_x.png, skills.png"))
    print(headline(rows))
    return 0
