"""A run directory and what every learner's run keeps in it: the metrics file, the wandb run, the
episode windows, opening a new run or the checkpoint a resumed one continues from, and the config of
a run to resume. The learners' loops (:mod:`mtnerve.train` for PPO, :mod:`mtnerve.train_sac` for SAC)
are built on it.
"""

from __future__ import annotations

import json
import math
import os
import random
import secrets
import sys
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mtnerve.checkpoint import CheckpointError, latest_checkpoint, list_checkpoints, load_checkpoint
from mtnerve.config import Config, config_from_dict, load_config
from mtnerve.distributed import Comm
from mtnerve.envs.group import Episode
from mtnerve.files import atomic_write_bytes

EPISODE_WINDOW = 10  # per-walker returns are the mean of the last this-many finished episodes


class TrainingError(RuntimeError):
    """The run stopped (e.g. non-finite loss); the message says why and which checkpoint is the last good one."""


@dataclass
class TrainResult:
    run_dir: Path
    global_step: int
    iteration: int
    last_row: dict[str, Any] = field(default_factory=dict)
    policy: Any = None  # the trained Policy, and the ObsNormalizer (or None), for in-process use
    obs_normalizer: Any = None


# ---------------------------------------------------------------------- metrics file
class MetricsLog:
    """``metrics.jsonl``: one JSON object per iteration, each with ``global_step``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def truncate_after(self, global_step: int) -> None:
        """Keep only complete rows up to ``global_step`` (a resumed run rewrites the rest)."""
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line torn by a kill
            if row.get("global_step", math.inf) <= global_step:
                kept.append(line)
        atomic_write_bytes(self.path, lambda f: f.write("".join(k + "\n" for k in kept).encode()))

    def append(self, row: dict[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(row, allow_nan=False, default=float) + "\n")
            f.flush()


def finite_or_none(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def wandb_run(cfg: Config, run_dir: Path):
    mode = cfg.wandb.mode or os.environ.get("WANDB_MODE") or "offline"
    if mode == "disabled":
        return None
    import wandb

    id_file = run_dir / "wandb_id.txt"
    run_id = id_file.read_text().strip() if id_file.exists() else secrets.token_hex(4)
    id_file.write_text(run_id)
    try:
        return wandb.init(
            project=cfg.wandb.project,
            entity=cfg.wandb.entity,
            name=cfg.wandb.name or run_dir.name,
            id=run_id,
            resume="allow",
            mode=mode,
            dir=str(run_dir),
            config=cfg.to_dict(),
        )
    except Exception as exc:  # noqa: BLE001 -- no API key, no network, a refused login: all say the same
        raise TrainingError(
            f"wandb could not start in mode {mode!r} ({type(exc).__name__}: {str(exc).strip()}); "
            "WANDB_MODE=offline logs without an account or network (sync later with `wandb sync`), "
            "WANDB_MODE=disabled turns wandb off"
        ) from None


# ---------------------------------------------------------------------- the run's state
class EpisodeWindows:
    """The last :data:`EPISODE_WINDOW` finished episodes of every body: returns, lengths, distances (torso x, m)."""

    def __init__(self, num_tasks: int) -> None:
        self.returns = [deque(maxlen=EPISODE_WINDOW) for _ in range(num_tasks)]
        self.lengths = [deque(maxlen=EPISODE_WINDOW) for _ in range(num_tasks)]
        self.distances = [deque(maxlen=EPISODE_WINDOW) for _ in range(num_tasks)]

    def add(self, episodes: list[Episode]) -> None:
        for ep in episodes:
            self.returns[ep.task].append(ep.ret)
            self.lengths[ep.task].append(ep.length)
            self.distances[ep.task].append(ep.distance)

    def row(self, names: list[str]) -> dict[str, float | None]:
        """``return/<name>``, ``length/<name>``, ``distance/<name>``: each window's mean (None while empty)."""
        out: dict[str, float | None] = {}
        for name, w, lw, dw in zip(names, self.returns, self.lengths, self.distances):
            out[f"return/{name}"] = float(np.mean(w)) if w else None
            out[f"length/{name}"] = float(np.mean(lw)) if lw else None
            out[f"distance/{name}"] = float(np.mean(dw)) if dw else None
        return out

    def state_dict(self) -> dict[str, list[list[float]]]:
        return {
            "episode_returns": [list(w) for w in self.returns],
            "episode_lengths": [list(w) for w in self.lengths],
            "episode_distances": [list(w) for w in self.distances],
        }

    def load_state_dict(self, ckpt: dict[str, Any]) -> None:
        empty = [[] for _ in self.returns]
        for windows, key in (
            (self.returns, "episode_returns"),
            (self.lengths, "episode_lengths"),
            (self.distances, "episode_distances"),
        ):
            for w, saved in zip(windows, ckpt.get(key, empty)):
                w.extend(saved)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# ---------------------------------------------------------------------- starting and continuing
def open_run(run_dir: Path, resume: bool, comm: Comm) -> dict[str, Any] | None:
    """The checkpoint a resumed run continues from (None for a new run), after refusing a resume with
    nothing to continue, a new run over an existing one, or a resume with another number of processes."""
    if not resume:
        if list_checkpoints(run_dir):
            raise TrainingError(f"{run_dir} already holds a run with checkpoints; continue it with --resume {run_dir}")
        return None
    ckpt_path = latest_checkpoint(run_dir)
    if ckpt_path is None:
        raise CheckpointError(
            f"{run_dir}: nothing to resume, no checkpoint in {run_dir / 'checkpoints'} (a run stopped before "
            "its first checkpoint, every train.checkpoint_every iterations, kept nothing: start it again from its config)"
        )
    ckpt = load_checkpoint(ckpt_path)
    saved = int(ckpt.get("world_size", 1))
    if saved != comm.world:
        raise CheckpointError(
            f"{ckpt_path}: the run was trained by {saved} process{'es' * (saved > 1)} (torchrun --nproc_per_node "
            f"× --nnodes), this resume has {comm.world}; continue it with {saved} (each holds its envs' and RNGs' state)"
        )
    return ckpt


def to_cpu(obj: Any) -> Any:
    """``obj`` (nested dicts, lists, tuples) with every tensor on the CPU (CPU tensors are kept as they are)."""
    if isinstance(obj, Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def resume_config(run_dir: str | Path, overrides: list[str] | None = None) -> Config:
    """The config of an existing run (its ``config.yaml``), with optional overrides (e.g. a longer ``train.total_steps``)."""
    path = Path(run_dir) / "config.yaml"
    if path.is_file() and path.read_text().strip():
        return load_config(path, overrides)
    # No config.yaml, or an empty one (deleted, or cut by a full disk): the newest checkpoint holds the
    # run's config. Falling back to the built-in defaults would train another run under this one's name.
    ckpt_path = latest_checkpoint(run_dir)
    if ckpt_path is None:
        raise CheckpointError(f"{run_dir}: not a run directory (no config.yaml and no checkpoint)")
    print(f"mtnerve: {path} is missing or empty; resuming with the config saved in {ckpt_path}", file=sys.stderr)
    return config_from_dict(load_checkpoint(ckpt_path)["config"], overrides, near=ckpt_path)
