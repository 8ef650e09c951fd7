"""The training loop: multi-task PPO of one shared policy over every body of a config.

Per iteration: collect ``steps_per_env`` control steps from every environment of every body with
one batched policy forward per step (:mod:`mtnerve.ppo.rollout`), compute GAE for all bodies at
once, run the PPO update, log one metrics row (``metrics.jsonl``, wandb, the progress bar), and
every ``checkpoint_every`` iterations (and at the end) write a checkpoint. A run directory holds
``config.yaml`` (the resolved config), ``metrics.jsonl`` and ``checkpoints/``; ``resume=True``
continues from its newest checkpoint and ends at the same total step count. The steps are named
functions over one :class:`Run` (:func:`build_run`, :func:`restore`, :func:`iterate`,
:func:`save_run`, …); started by torchrun, each process is one rank of a data-parallel run
(``docs/scaling.md``). A config of ``algo: sac`` or ``algo: diayn`` is handed to :mod:`mtnerve.train_sac`,
the off-policy loop on the same run machinery (:mod:`mtnerve.rundir`).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from mtnerve import distributed
from mtnerve.checkpoint import (
    body_records,
    check_compatible,
    latest_checkpoint,
    load_policy_state,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from mtnerve.config import Config, check_world, save_config
from mtnerve.distributed import Comm, launched_world, resolve_device
from mtnerve.envs.group import EnvStepper, Episode, TaskEnvs, build_tasks, observes_contacts, reset_tasks
from mtnerve.inference import init_from_checkpoint
from mtnerve.models import build_model
from mtnerve.models.base import Policy
from mtnerve.ppo.buffer import RolloutBuffer, TaskBatch
from mtnerve.ppo.gae import compute_gae
from mtnerve.ppo.normalizer import ObsNormalizer, RewardScaler
from mtnerve.ppo.ppo import NonFiniteError, PPOUpdater
from mtnerve.ppo.rollout import EnvShare, RolloutTimes, collect_rollout
from mtnerve.precision import bf16_warning, matmul_precision
from mtnerve.progress import bar_text, progress, summary_from_metrics
from mtnerve.rundir import (
    EPISODE_WINDOW,
    EpisodeWindows,
    MetricsLog,
    TrainingError,
    TrainResult,
    finite_or_none,
    open_run,
    seed_everything,
    to_cpu,
    wandb_run,
)


# ---------------------------------------------------------------------- the run's state
@dataclass
class Run:
    """Everything one process of a run holds: its share of the envs (``envs`` per body of the
    config's ``envs_per_walker``, all of them in a one-process run), the policy on the update's
    device (and its copy on the rollout's, where that differs), optimiser, normalisers, rollout
    buffer and counters. Step counts are the whole run's, summed over all processes."""

    cfg: Config
    run_dir: Path
    comm: Comm
    device: torch.device
    names: list[str]
    tasks: list[TaskEnvs]
    stepper: EnvStepper
    policy: Policy
    rollout_policy: Policy
    rollout_device: torch.device
    updater: PPOUpdater
    obs_norm: ObsNormalizer | None
    reward_scaler: RewardScaler | None
    buffer: RolloutBuffer
    episodes: EpisodeWindows
    envs: int
    iteration: int = 0
    global_step: int = 0
    seconds_before: float = 0.0  # training time of earlier sessions of a resumed run
    clock: float = field(default_factory=time.perf_counter)  # when this session's training started

    @property
    def num_envs(self) -> int:
        """Environments of the whole run, over all bodies and processes."""
        return self.cfg.env.num_envs

    @property
    def steps_per_env_total(self) -> int:
        return math.ceil(self.cfg.train.total_steps / self.num_envs)

    @property
    def total_steps(self) -> int:
        """``train.total_steps`` rounded up to whole control steps of every env."""
        return self.steps_per_env_total * self.num_envs

    @property
    def first_env(self) -> int:
        """The run-wide index of this process's first env of each body."""
        return self.comm.rank * self.envs


def build_run(cfg: Config, run_dir: Path, comm: Comm, device: torch.device, rollout_device: torch.device) -> Run:
    """The bodies, this process's envs, policy, optimiser, normalisers and buffer of a fresh run."""
    m = cfg.env.envs_per_walker // comm.world
    tasks = build_tasks(cfg.env, cfg.model.body_nodes, cfg.train.env_threads, envs=m)
    morphs = [t.morphology for t in tasks]
    policy = build_model(cfg.model, morphs).to(device)
    updater = PPOUpdater(policy, cfg.ppo, comm, m)
    p = cfg.ppo
    obs_norm = ObsNormalizer(clip=p.obs_clip, contact_obs=observes_contacts(cfg.env)) if p.norm_obs else None
    reward_scaler = RewardScaler(len(tasks), m, p.gamma, p.reward_clip) if p.norm_reward else None
    buffer = RolloutBuffer(p.steps_per_env, m, [b.obs_dim for b in morphs], [b.act_dim for b in morphs])
    rollout_policy = policy
    if rollout_device != device:
        with torch.random.fork_rng(devices=[]):  # its initial weights are overwritten: draw nothing from the run's RNG
            rollout_policy = build_model(cfg.model, morphs).to(rollout_device)
        rollout_policy.load_state_dict(policy.state_dict())
    return Run(
        cfg, run_dir, comm, device, cfg.env.task_names(), tasks, EnvStepper(tasks, cfg.train.env_threads), policy,
        rollout_policy, rollout_device, updater, obs_norm, reward_scaler, buffer, EpisodeWindows(len(tasks)), m,
    )  # fmt: skip


# ---------------------------------------------------------------------- starting and continuing
def restore(run: Run, ckpt: dict[str, Any]) -> None:
    """Continue from ``ckpt``: weights, optimiser, normalisers, RNGs, episode windows, counters."""
    check_compatible(ckpt, run.cfg, [t.morphology for t in run.tasks])
    load_policy_state(run.policy, ckpt)
    if run.rollout_policy is not run.policy:
        load_policy_state(run.rollout_policy, ckpt)
    run.updater.load_state_dict(ckpt["updater"])
    if run.obs_norm is not None:
        run.obs_norm.load_state_dict(ckpt["obs_normalizer"])
    if run.reward_scaler is not None:
        run.reward_scaler.load_state_dict(rank_share_of_scaler(ckpt["reward_scaler"], run))
    set_rng_state(ckpt["rank_rng"][run.comm.rank] if run.comm.world > 1 else ckpt["rng"])
    run.episodes.load_state_dict(ckpt)
    run.iteration, run.global_step = int(ckpt["iteration"]), int(ckpt["global_step"])
    run.seconds_before = float(ckpt.get("train_seconds", 0.0))


def start_fresh(run: Run, init_from: str | Path | None) -> None:
    """A new run: optionally its weights (and observation statistics) from another run's checkpoint."""
    if init_from is None:
        return
    report = init_from_checkpoint(run.policy, init_from, run.obs_norm, keep_fresh=run.cfg.train.init_fresh)
    if run.rollout_policy is not run.policy:
        run.rollout_policy.load_state_dict(run.policy.state_dict())
    if run.comm.main:
        print(
            f"initialised from {report.path}: {len(report.loaded)} tensors copied, fresh: {report.skipped}",
            file=sys.stderr,
        )


def reset_envs(run: Run, ckpt: dict[str, Any] | None) -> None:
    """Start every env: where the checkpoint holds env states, exactly where it left them (so a resumed
    run computes what the uninterrupted run would have); otherwise fresh episodes, reseeded from the
    iteration (checkpoints from before env states were saved must not replay the first episodes)."""
    reset_tasks(run.tasks, run.cfg.train.seed * 1_000_003 + run.iteration * 7919, run.first_env)
    if ckpt is not None and ckpt.get("envs") is not None:
        for task, saved in zip(run.tasks, ckpt["envs"], strict=True):
            task.load_state_dict(rank_share_of_envs(saved, run))


# ---------------------------------------------------------------------- one process's share of saved state
def rank_share_of_envs(saved: dict[str, Any], run: Run) -> dict[str, Any]:
    """A checkpoint's env state of one body (all the run's envs, in run-wide order) → this process's share."""
    if run.comm.world == 1:
        return saved
    lo, hi = run.first_env, run.first_env + run.envs
    return {k: v[lo:hi] for k, v in saved.items()}


def rank_share_of_scaler(saved: dict[str, Any], run: Run) -> dict[str, Any]:
    """A checkpoint's reward scaler (``returns`` of every env of the run, ``(tasks · n,)``) → this process's."""
    if run.comm.world == 1 or saved.get("returns") is None:
        return saved
    returns = saved["returns"].view(len(run.tasks), -1)[:, run.first_env : run.first_env + run.envs]
    return {**saved, "returns": returns.reshape(-1).clone()}


def gather_envs(run: Run) -> tuple[list[dict[str, Any]], Tensor | None, list[dict[str, Any]]]:
    """Every process's env states (per body, in run-wide env order), reward-scaler returns
    ``(tasks · n,)`` and RNG states (in rank order): what a checkpoint holds of each process."""
    mine = {
        "envs": [task.state_dict() for task in run.tasks],
        "returns": run.reward_scaler.returns.view(len(run.tasks), -1) if run.reward_scaler is not None else None,
        "rng": rng_state(),
    }
    parts = run.comm.gather_objects(mine)
    envs = [
        {k: torch.cat([p["envs"][i][k] for p in parts]) if k != "envs" else [e for p in parts for e in p["envs"][i]["envs"]]
         for k in parts[0]["envs"][i]}
        for i in range(len(run.tasks))
    ] if run.comm.world > 1 else mine["envs"]  # fmt: skip
    returns = None
    if run.reward_scaler is not None:
        returns = torch.cat([p["returns"] for p in parts], dim=1).reshape(-1)  # (tasks, K·m): run-wide env order
    return envs, returns, [p["rng"] for p in parts]


def save_run(run: Run) -> Path | None:
    """Write a checkpoint (rank 0; every process takes part in gathering its envs' state). Tensors are
    moved to the CPU, so the checkpoint loads on any machine."""
    envs, returns, rngs = gather_envs(run)
    if not run.comm.main:
        return None
    scaler = run.reward_scaler.state_dict() if run.reward_scaler is not None else None
    if scaler is not None:
        scaler["returns"] = returns
    state = {
        "iteration": run.iteration,
        "global_step": run.global_step,
        "config": run.cfg.to_dict(),
        "bodies": body_records(run.cfg.env, [t.morphology for t in run.tasks]),
        "policy": to_cpu(run.policy.state_dict()),
        "obs_normalizer": run.obs_norm.state_dict() if run.obs_norm is not None else None,
        "reward_scaler": scaler,
        "updater": to_cpu(run.updater.state_dict()),
        "rng": rngs[0],
        **run.episodes.state_dict(),
        "envs": envs,
        "train_seconds": run.seconds_before + (time.perf_counter() - run.clock),
        "world_size": run.comm.world,
    }
    if run.comm.world > 1:
        state["rank_rng"] = rngs
    return save_checkpoint(state, run.run_dir, run.iteration, run.cfg.train.keep_checkpoints)


# ---------------------------------------------------------------------- one iteration
@dataclass
class IterationResult:
    stats: dict[str, float]
    times: RolloutTimes
    episodes: list[Episode]  # finished in this iteration, in every process
    update_s: float
    lr: float


def collect(run: Run, steps: int) -> tuple[RolloutTimes, list[Episode]]:
    """This process's rollout of ``steps`` control steps into ``run.buffer``; the finished episodes of
    every process. A data-parallel rank acts with its rows of the run-wide exploration noise and
    normalises with every rank's statistics of each step (see :func:`share_rollout`), so K ranks
    collect what one process holding all the envs would."""
    t = run.cfg.train
    share = EnvShare(run.first_env, run.envs, run.cfg.env.envs_per_walker) if run.comm.world > 1 else None
    torch.set_num_threads(t.rollout_threads)
    times = collect_rollout(run.rollout_policy, run.tasks, run.buffer, run.obs_norm, run.reward_scaler, steps,
                            run.stepper, run.rollout_device, share)  # fmt: skip
    torch.set_num_threads(t.torch_threads)
    if share is None:
        return times, times.episodes
    # Every rank's episodes, in the order one process would have finished them (step, body, env).
    mine = [(step, i, share.first + j, ep) for (step, i, j), ep in zip(times.episode_keys, times.episodes, strict=True)]
    every = sorted((x for part in run.comm.gather_objects(mine) for x in part), key=lambda x: x[:3])
    return times, [ep for *_, ep in every]


def share_rollout(run: Run) -> None:
    """Tie a data-parallel rank's normalisers to the other ranks': each step's statistics are summed
    over the ranks (in rank order, so every rank gets the same numbers)."""
    if run.comm.world == 1:
        return
    for norm in (run.obs_norm, run.reward_scaler):
        if norm is not None:
            norm.share(lambda x: torch.stack(run.comm.gather(x)).sum(0))


def advantages(run: Run, steps: int) -> None:
    """GAE of the buffer's first ``steps`` rows (per env, so a process needs only its own envs)."""
    b, p = run.buffer, run.cfg.ppo
    adv, ret = compute_gae(b.rewards[:steps], b.values[:steps], b.terminated[:steps], b.truncated[:steps],
                           b.final_values[:steps], b.last_values, p.gamma, p.gae_lambda)  # fmt: skip
    b.advantages[:steps], b.returns[:steps] = adv, ret


def update(run: Run) -> dict[str, float]:
    """The PPO update on the buffer's samples, on ``run.device``; the rollout's copy of the policy follows."""
    batches = run.buffer.task_batches()
    if run.device.type != "cpu":
        batches = [TaskBatch(**{f.name: getattr(b, f.name).to(run.device) for f in fields(b)}) for b in batches]
    try:
        with matmul_precision(run.cfg.train.precision):  # the update only: see mtnerve/precision.py
            stats = run.updater.update(batches, value_only=run.iteration < run.cfg.ppo.value_warmup_iterations)
    except NonFiniteError as exc:
        last = latest_checkpoint(run.run_dir)
        raise TrainingError(
            f"training stopped at iteration {run.iteration + 1} (global step {run.global_step}): {exc}. "
            f"Last good checkpoint: {last or 'none written yet'}"
        ) from None
    if run.rollout_policy is not run.policy:
        run.rollout_policy.load_state_dict(run.policy.state_dict())
    return stats


def iterate(run: Run) -> IterationResult:
    """One iteration: rollout, GAE, update; advances the run's counters and episode windows."""
    # From the steps done, not the iteration count: a run extended after a short last iteration
    # (--resume with a larger total) still ends at its new total.
    steps = min(run.cfg.ppo.steps_per_env, run.steps_per_env_total - run.global_step // run.num_envs)
    lr = run.updater.start_iteration(run.global_step / run.total_steps)
    times, episodes = collect(run, steps)
    advantages(run, steps)
    t_update = time.perf_counter()
    stats = update(run)
    update_s = time.perf_counter() - t_update
    run.iteration += 1
    run.global_step += steps * run.num_envs
    run.episodes.add(episodes)
    return IterationResult(stats, times, episodes, update_s, lr)


def metrics_row(run: Run, it: IterationResult, elapsed: float, steps_done: int) -> dict[str, Any]:
    """The iteration's row of ``metrics.jsonl``: counters, episode windows, update statistics, speed and times."""
    row: dict[str, Any] = {"global_step": run.global_step, "iteration": run.iteration}
    row.update(run.episodes.row(run.names))
    row["episodes"] = len(it.episodes)
    for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance", "grad_norm"):
        row[k] = finite_or_none(it.stats[k])
    row["lr"] = it.lr
    row["epochs"] = it.stats["epochs"]
    row["sps"] = steps_done / elapsed
    row["time/env_s"] = it.times.env_s
    row["time/policy_s"] = it.times.policy_s
    row["time/update_s"] = it.update_s
    row["time/total_s"] = run.seconds_before + (time.perf_counter() - run.clock)  # over all sessions of the run
    return row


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
    Started by torchrun with several processes, this process is one rank of a data-parallel run
    (:mod:`mtnerve.ppo.data_parallel`); rank 0 writes the run directory.
    """
    if resume and init_from is not None:
        raise TrainingError("--init-from starts a new run; a resumed run already has its weights")
    if cfg.algo in ("sac", "diayn"):  # DIAYN is SAC with skills
        from mtnerve.train_sac import train_sac  # the other learner's loop, on the same run machinery

        return train_sac(cfg, run_dir, resume=resume, max_iterations=max_iterations, init_from=init_from)
    device = resolve_device(cfg.train.device, "train.device")
    rollout_device = resolve_device(cfg.train.rollout_device, "train.rollout_device")
    check_world(cfg, launched_world())
    joined = not torch.distributed.is_initialized()
    comm = distributed.start(device)
    try:
        return _train(cfg, Path(run_dir), comm, device, rollout_device, resume, max_iterations, init_from)
    finally:
        if joined:
            distributed.stop()


def _train(
    cfg: Config, run_dir: Path, comm: Comm, device: torch.device, rollout_device: torch.device, resume: bool,
    max_iterations: int | None, init_from: str | Path | None,
) -> TrainResult:  # fmt: skip
    torch.set_num_threads(cfg.train.torch_threads)
    ckpt = open_run(run_dir, resume, comm)
    comm.barrier()  # every rank has looked at the run dir before rank 0 changes it
    # On every rank: the same initial weights, and one generator state the ranks keep in step (each
    # draws every env's exploration noise and uses its own envs' rows; mtnerve/ppo/rollout.py).
    seed_everything(cfg.train.seed)
    if comm.main and (warning := bf16_warning(cfg.train.precision)) is not None:
        print(f"mtnerve: {warning}", file=sys.stderr)

    run = build_run(cfg, run_dir, comm, device, rollout_device)
    share_rollout(run)
    if ckpt is None:
        start_fresh(run, init_from)  # before the run dir is made: a refused --init-from leaves no run behind
    if comm.main:
        run_dir.mkdir(parents=True, exist_ok=True)
    metrics = MetricsLog(run_dir / "metrics.jsonl") if comm.main else None
    if ckpt is not None:
        restore(run, ckpt)
        if metrics is not None:
            save_config(cfg, run_dir / "config.yaml")  # only now: a refused resume leaves the run as it was
            metrics.truncate_after(run.global_step)
            if run.global_step >= run.total_steps:
                print(f"mtnerve: the run already has {run.global_step} env steps, train.total_steps is "
                      f"{cfg.train.total_steps}: nothing to train (a larger --total-steps extends it)", file=sys.stderr)  # fmt: skip
    else:
        if metrics is not None and metrics.path.exists():
            metrics.path.unlink()
        if metrics is not None:
            save_config(cfg, run_dir / "config.yaml")
    reset_envs(run, ckpt)

    wb = wandb_run(cfg, run_dir) if comm.main else None
    bar = progress(run.total_steps, run.global_step, cfg.train.progress and comm.main)
    run.clock = time.perf_counter()
    row: dict[str, Any] = {}
    done_here = 0
    try:
        while run.global_step < run.total_steps and (max_iterations is None or done_here < max_iterations):
            t_iter = time.perf_counter()
            step_before = run.global_step
            it = iterate(run)
            done_here += 1
            row = metrics_row(run, it, time.perf_counter() - t_iter, run.global_step - step_before)
            if metrics is not None:
                metrics.append(row)
            if wb is not None:
                wb.log({k: v for k, v in row.items() if v is not None}, step=run.global_step)
            if run.iteration % cfg.train.checkpoint_every == 0 or run.global_step >= run.total_steps:
                save_run(run)
            bar.update(run.global_step - step_before)
            bar.set_postfix_str(bar_text(row, run.names))  # metres per episode (mtnerve/progress.py says why)
    finally:
        bar.close()
        run.stepper.close()
        for task in run.tasks:
            task.close()
        if wb is not None:
            wb.finish()
    if metrics is not None and cfg.train.progress and done_here:
        print(summary_from_metrics(metrics.path, run.names, EPISODE_WINDOW), file=sys.stderr)
    return TrainResult(run_dir, run.global_step, run.iteration, row, run.policy, run.obs_norm)
