"""The training loop: multi-task PPO of one shared policy over every body of a config.

Per iteration: collect ``steps_per_env`` control steps from every environment of every body with
one batched policy forward per step (:mod:`mtnerve.ppo.rollout`), compute GAE for all bodies at
once, run the PPO update, log one metrics row (``metrics.jsonl``, wandb, the progress bar), and
every ``checkpoint_every`` iterations (and at the end) write a checkpoint. A run directory holds
``config.yaml`` (the resolved config), ``metrics.jsonl`` and ``checkpoints/``; ``resume=True``
continues from its newest checkpoint and ends at the same total step count.
"""

from __future__ import annotations

import json
import math
import os
import random
import secrets
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mtnerve.checkpoint import (
    CheckpointError,
    check_compatible,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_policy_state,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from mtnerve.config import Config, config_from_dict, load_config, save_config
from mtnerve.files import atomic_write_bytes
from mtnerve.models import build_model
from mtnerve.ppo.buffer import RolloutBuffer
from mtnerve.ppo.gae import compute_gae
from mtnerve.ppo.normalizer import ObsNormalizer, RewardScaler
from mtnerve.ppo.ppo import NonFiniteError, PPOUpdater
from mtnerve.ppo.rollout import EnvStepper, TaskEnvs, collect_rollout, make_env_fn, task_names
from mtnerve.precision import bf16_warning, matmul_precision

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


def bar_names(names: list[str], width: int = 6) -> dict[str, str]:
    """Each body's label in the progress bar: its first ``width`` characters, or the whole name for
    every body where two of those prefixes would be the same (a dict keyed by label would drop one)."""
    short = [name[:width] for name in names]
    if len(set(short)) < len(short):
        short = list(names)
    return dict(zip(names, short))


def _finite_or_none(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _wandb_run(cfg: Config, run_dir: Path):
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


# ---------------------------------------------------------------------- the loop
def train(
    cfg: Config,
    run_dir: str | Path,
    *,
    resume: bool = False,
    max_iterations: int | None = None,
    init_from: str | Path | None = None,
) -> TrainResult:
    """Train (or, with ``resume``, continue) the run in ``run_dir``.

    ``max_iterations`` stops after that many iterations of this call (for tests and smoke runs);
    a stopped run continues with ``resume=True``. ``init_from`` starts a new run from the weights
    (and observation statistics) of another run's checkpoint whose names and shapes match — the
    shared propagation and output weights of a graph model carry over to new bodies (fine-tuning).
    """
    if resume and init_from is not None:
        raise TrainingError("--init-from starts a new run; a resumed run already has its weights")
    run_dir = Path(run_dir)
    torch.set_num_threads(cfg.train.torch_threads)
    ckpt = None
    if resume:
        ckpt_path = latest_checkpoint(run_dir)
        if ckpt_path is None:
            raise CheckpointError(
                f"{run_dir}: nothing to resume, no checkpoint in {run_dir / 'checkpoints'} (a run stopped before "
                "its first checkpoint, every train.checkpoint_every iterations, kept nothing: start it again from its config)"
            )
        ckpt = load_checkpoint(ckpt_path)
    elif list_checkpoints(run_dir):
        raise TrainingError(f"{run_dir} already holds a run with checkpoints; continue it with --resume {run_dir}")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)

    random.seed(cfg.train.seed)
    np.random.seed(cfg.train.seed)
    torch.manual_seed(cfg.train.seed)

    if (warning := bf16_warning(cfg.train.precision)) is not None:
        print(f"mtnerve: {warning}", file=sys.stderr)

    # --- bodies, policy, optimiser, normalisers
    names = task_names(cfg.env)
    short = bar_names(names)
    n, T = cfg.env.envs_per_walker, cfg.ppo.steps_per_env
    tasks = [TaskEnvs([make_env_fn(cfg.env, i, cfg.model.body_nodes)] * n, threads=cfg.train.env_threads) for i in range(len(names))]
    morphs = [t.morphology for t in tasks]
    policy = build_model(cfg.model, morphs)
    updater = PPOUpdater(policy, cfg.ppo)
    obs_norm = ObsNormalizer(clip=cfg.ppo.obs_clip) if cfg.ppo.norm_obs else None
    reward_scaler = RewardScaler(len(tasks), n, cfg.ppo.gamma, cfg.ppo.reward_clip) if cfg.ppo.norm_reward else None
    buffer = RolloutBuffer(T, n, [m.obs_dim for m in morphs], [m.act_dim for m in morphs])
    windows = [deque(maxlen=EPISODE_WINDOW) for _ in names]
    length_windows = [deque(maxlen=EPISODE_WINDOW) for _ in names]
    distance_windows = [deque(maxlen=EPISODE_WINDOW) for _ in names]  # torso x travelled, metres

    E = len(tasks) * n
    steps_per_env_total = math.ceil(cfg.train.total_steps / E)
    total_steps = steps_per_env_total * E  # rounded up to whole control steps of every env
    iteration, global_step = 0, 0
    seconds_before = 0.0  # training time of earlier sessions of a resumed run

    metrics = MetricsLog(run_dir / "metrics.jsonl")
    if ckpt is not None:
        check_compatible(ckpt, cfg, morphs)
        load_policy_state(policy, ckpt)
        updater.load_state_dict(ckpt["updater"])
        if obs_norm is not None:
            obs_norm.load_state_dict(ckpt["obs_normalizer"])
        if reward_scaler is not None:
            reward_scaler.load_state_dict(ckpt["reward_scaler"])
        set_rng_state(ckpt["rng"])
        for w, lw, saved, saved_len in zip(windows, length_windows, ckpt["episode_returns"], ckpt["episode_lengths"]):
            w.extend(saved), lw.extend(saved_len)
        for dw, saved in zip(distance_windows, ckpt.get("episode_distances", [[] for _ in names])):
            dw.extend(saved)
        iteration, global_step = int(ckpt["iteration"]), int(ckpt["global_step"])
        seconds_before = float(ckpt.get("train_seconds", 0.0))
        save_config(cfg, run_dir / "config.yaml")  # only now: a refused resume leaves the run as it was
        metrics.truncate_after(global_step)
        if global_step >= total_steps:
            print(f"mtnerve: the run already has {global_step} env steps, train.total_steps is "
                  f"{cfg.train.total_steps}: nothing to train (a larger --total-steps extends it)", file=sys.stderr)  # fmt: skip
    else:
        if metrics.path.exists():
            metrics.path.unlink()
        if init_from is not None:
            from mtnerve.inference import init_from_checkpoint

            try:
                report = init_from_checkpoint(policy, init_from, obs_norm)
            except Exception:
                if created and not any(run_dir.iterdir()):
                    run_dir.rmdir()  # a refused --init-from leaves no run behind
                raise
            print(
                f"initialised from {report.path}: {len(report.loaded)} tensors copied, fresh: {report.skipped}",
                file=sys.stderr,
            )
        save_config(cfg, run_dir / "config.yaml")

    def checkpoint() -> Path:
        state = {
            "iteration": iteration,
            "global_step": global_step,
            "config": cfg.to_dict(),
            "bodies": [m.describe() for m in morphs],
            "policy": policy.state_dict(),
            "obs_normalizer": obs_norm.state_dict() if obs_norm is not None else None,
            "reward_scaler": reward_scaler.state_dict() if reward_scaler is not None else None,
            "updater": updater.state_dict(),
            "rng": rng_state(),
            "episode_returns": [list(w) for w in windows],
            "episode_lengths": [list(w) for w in length_windows],
            "episode_distances": [list(w) for w in distance_windows],
            "envs": [task.state_dict() for task in tasks],
            "train_seconds": seconds_before + (time.perf_counter() - start_time),
        }
        return save_checkpoint(state, run_dir, iteration, cfg.train.keep_checkpoints)

    # A resumed run continues every environment exactly where the checkpoint left it (so it computes
    # what the uninterrupted run would have). Checkpoints from before env states were saved restart
    # the envs from fresh episodes, reseeded from the iteration so they do not replay the first ones.
    env_seed = cfg.train.seed * 1_000_003 + iteration * 7919
    for i, task in enumerate(tasks):
        task.reset(seed=env_seed + 1000 * i)
    if ckpt is not None and ckpt.get("envs") is not None:
        for task, saved in zip(tasks, ckpt["envs"], strict=True):
            task.load_state_dict(saved)

    stepper = EnvStepper(tasks, cfg.train.env_threads)
    wb = _wandb_run(cfg, run_dir)
    bar = tqdm(total=total_steps, initial=global_step, unit="step", disable=not cfg.train.progress, dynamic_ncols=True)
    start_time, start_step = time.perf_counter(), global_step
    row: dict[str, Any] = {}
    done_here = 0
    try:
        while global_step < total_steps and (max_iterations is None or done_here < max_iterations):
            t_iter = time.perf_counter()
            # From the steps done, not the iteration count: a run extended after a short last iteration
            # (--resume with a larger total) still ends at its new total.
            steps = min(T, steps_per_env_total - global_step // E)
            lr = updater.start_iteration(global_step / total_steps)
            torch.set_num_threads(cfg.train.rollout_threads)
            times = collect_rollout(policy, tasks, buffer, obs_norm, reward_scaler, steps, stepper)
            torch.set_num_threads(cfg.train.torch_threads)
            adv, ret = compute_gae(
                buffer.rewards[:steps],
                buffer.values[:steps],
                buffer.terminated[:steps],
                buffer.truncated[:steps],
                buffer.final_values[:steps],
                buffer.last_values,
                cfg.ppo.gamma,
                cfg.ppo.gae_lambda,
            )
            buffer.advantages[:steps], buffer.returns[:steps] = adv, ret
            t_update = time.perf_counter()
            try:
                with matmul_precision(cfg.train.precision):  # the update only: see mtnerve/precision.py
                    stats = updater.update(buffer.task_batches())
            except NonFiniteError as exc:
                last = latest_checkpoint(run_dir)
                raise TrainingError(
                    f"training stopped at iteration {iteration + 1} (global step {global_step}): {exc}. "
                    f"Last good checkpoint: {last or 'none written yet'}"
                ) from None
            update_s = time.perf_counter() - t_update
            iteration += 1
            done_here += 1
            global_step += steps * E

            for ep in times.episodes:
                windows[ep.task].append(ep.ret)
                length_windows[ep.task].append(ep.length)
                distance_windows[ep.task].append(ep.distance)
            elapsed = time.perf_counter() - t_iter
            row = {"global_step": global_step, "iteration": iteration}
            for name, w, lw, dw in zip(names, windows, length_windows, distance_windows):
                row[f"return/{name}"] = float(np.mean(w)) if w else None
                row[f"length/{name}"] = float(np.mean(lw)) if lw else None
                row[f"distance/{name}"] = float(np.mean(dw)) if dw else None
            row["episodes"] = len(times.episodes)
            for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance", "grad_norm"):
                row[k] = _finite_or_none(stats[k])
            row["lr"] = lr
            row["epochs"] = stats["epochs"]
            row["sps"] = steps * E / elapsed
            row["time/env_s"] = times.env_s
            row["time/policy_s"] = times.policy_s
            row["time/update_s"] = update_s
            row["time/total_s"] = seconds_before + (time.perf_counter() - start_time)  # over all sessions of the run
            metrics.append(row)
            if wb is not None:
                wb.log({k: v for k, v in row.items() if v is not None}, step=global_step)

            if iteration % cfg.train.checkpoint_every == 0 or global_step >= total_steps:
                checkpoint()
            bar.update(steps * E)
            recent = {short[name]: f"{row[f'return/{name}']:.0f}" for name in names if row[f"return/{name}"] is not None}
            bar.set_postfix(sps=f"{(global_step - start_step) / (time.perf_counter() - start_time):.0f}", **recent)
    finally:
        bar.close()
        stepper.close()
        for task in tasks:
            task.close()
        if wb is not None:
            wb.finish()
    return TrainResult(run_dir, global_step, iteration, row, policy, obs_norm)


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
    return config_from_dict(load_checkpoint(ckpt_path)["config"], overrides)
