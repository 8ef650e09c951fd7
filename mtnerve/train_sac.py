"""The SAC training loop (``algo: sac``): every body's envs act, their transitions go into the body's
replay buffer, and each body's actor and critics take gradient steps on minibatches of it.

Per control step of every env of every body::

    a ~ U(−1, 1)^A                       while a body has taken fewer than sac.learning_starts env steps
    a ~ tanh(N(μ(s), σ(s)))              after: the actor's squashed Gaussian (mtnerve/sac/sac.py)
    step the env with low + (a + 1)(high − low)/2   (the actuators' control range, as PPO's clip)
    store (s, a, r, s′, terminated)      s′ the true last observation of an episode the time limit cut
    n · sac.updates_per_step times:      one SAC update per body on sac.batch_size of its transitions

Every ``sac.steps_per_iteration`` control steps one metrics row is written (``metrics.jsonl``, wandb, the
progress bar), and every ``train.checkpoint_every`` rows a checkpoint, with the replay buffers beside it
(``replay/<body>-<iteration>.npz``, ``sac.save_buffer``). A resume with the buffers continues exactly; one
without them (a clone that holds only what was committed) refills each buffer under the current policy
before it learns on, and its metrics row says so (``replay_refilled``). The run directory, metrics,
checkpoints and wandb are the same as PPO's (:mod:`mtnerve.rundir`).

``algo: diayn`` is this loop with skills (:class:`mtnerve.diayn.skills.SkillLearner`): every env holds a
skill for its episode, the actor and critics see its one-hot beside the observation, the buffer keeps
the skill and the discriminator's view of ``s′``, and each minibatch's reward is DIAYN's, computed with
the current discriminator, which then takes its own step on the same minibatch.
"""

from __future__ import annotations

import math
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mtnerve.checkpoint import (
    CheckpointError,
    body_records,
    check_compatible,
    latest_checkpoint,
    load_checkpoint,
    load_policy_state,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from mtnerve.config import Config, ConfigError, save_config
from mtnerve.diayn.skills import SkillLearner, prior_columns
from mtnerve.distributed import SINGLE, launched_world
from mtnerve.envs.group import EnvStepper, Episode, TaskEnvs, build_tasks, reset_tasks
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
from mtnerve.sac.buffer import FIELDS, ReplayBuffer
from mtnerve.sac.policy import GraphTwinQ, SACPolicy
from mtnerve.sac.sac import SAC, SACHyper

REPLAY_DIR = "replay"


@dataclass
class SACRun:
    """Everything a SAC run holds: the envs, the actor (a :class:`SACPolicy`, the learner's), the learner
    (every body's critics and temperatures), one replay buffer per body, the generators and the counters."""

    cfg: Config
    run_dir: Path
    names: list[str]
    tasks: list[TaskEnvs]
    stepper: EnvStepper
    policy: SACPolicy
    learner: SAC
    buffers: list[ReplayBuffer]
    episodes: EpisodeWindows
    sample_rng: np.random.Generator  # the minibatches' rows
    explore_rng: np.random.Generator  # the uniform actions before learning starts
    skills: SkillLearner | None = None  # algo: diayn
    warm: bool = False  # started from another run's weights: it acts with its policy from the first step
    iteration: int = 0
    global_step: int = 0
    update_debt: float = 0.0  # gradient steps owed (fractional when n · updates_per_step is not whole)
    updates: int = 0
    seconds_before: float = 0.0
    clock: float = field(default_factory=time.perf_counter)

    @property
    def envs(self) -> int:
        return self.cfg.env.envs_per_walker

    @property
    def num_envs(self) -> int:
        return self.cfg.env.num_envs

    @property
    def total_steps(self) -> int:
        """``train.total_steps`` rounded up to whole control steps of every env."""
        return math.ceil(self.cfg.train.total_steps / self.num_envs) * self.num_envs

    @property
    def body_steps(self) -> int:
        """Env steps each body has taken (every body steps its ``n`` envs at every control step)."""
        return self.global_step // len(self.tasks)


def hyper(cfg: Config) -> SACHyper:
    s = cfg.sac
    if cfg.algo == "diayn":  # the paper's fixed temperature
        return SACHyper(gamma=s.gamma, tau=s.tau, lr=s.lr, batch_size=s.batch_size, hidden=tuple(s.hidden),
                        alpha=cfg.diayn.alpha, learn_alpha=False)  # fmt: skip
    return SACHyper(gamma=s.gamma, tau=s.tau, lr=s.lr, batch_size=s.batch_size, hidden=tuple(s.hidden),
                    alpha=s.alpha, learn_alpha=s.learn_alpha, target_entropy=s.target_entropy)  # fmt: skip


def build_sac_run(cfg: Config, run_dir: Path) -> SACRun:
    """The envs, actor, learner and empty buffers of a fresh run (weights drawn from the seeded RNG)."""
    tasks = build_tasks(cfg.env, body_nodes=False, threads=cfg.train.env_threads)
    morphs = [t.morphology for t in tasks]
    policy = SACPolicy(cfg, morphs)
    k = policy.skills  # 0 unless DIAYN
    noise = torch.Generator().manual_seed(cfg.train.seed * 1_000_003)
    critics = GraphTwinQ(cfg, morphs, k) if cfg.sac.critic == "graph" else None
    learner = SAC([(m.obs_dim + k, m.act_dim) for m in morphs], hyper(cfg), generator=noise, actor=policy,
                  critics=critics)  # fmt: skip
    skills = None
    if cfg.algo == "diayn":
        d = cfg.diayn
        try:
            columns = [prior_columns(m, d.prior) for m in morphs]
        except ValueError as exc:  # a prior the body cannot give (x-y of a planar walker): before the run dir
            raise ConfigError(f"diayn.prior: {exc}") from None
        skills = SkillLearner(d.skills, [t.n for t in tasks], columns, [m.obs_dim for m in morphs], d.hidden, d.lr,
                              cfg.train.seed, fixed=d.finetune_skill)  # fmt: skip
    extras = [{} if skills is None else {"skill": 1, "next_feat": w} for w in (skills.feature_widths() if skills
              else [0] * len(morphs))]  # fmt: skip
    buffers = [ReplayBuffer(cfg.sac.buffer_size, m.obs_dim + k, m.act_dim, e) for m, e in zip(morphs, extras)]
    return SACRun(
        cfg, run_dir, cfg.env.task_names(), tasks, EnvStepper(tasks, cfg.train.env_threads), policy, learner,
        buffers, EpisodeWindows(len(tasks)), np.random.default_rng([cfg.train.seed, 1]),
        np.random.default_rng([cfg.train.seed, 2]), skills,
    )  # fmt: skip


# ---------------------------------------------------------------------- acting and storing
def act(run: SACRun, obs: list[np.ndarray], learning: bool) -> list[np.ndarray]:
    """Each body's actions in (−1, 1), ``(n, A)``: uniform before learning starts, else the actor's samples
    on ``obs`` (the observations, with the skills' one-hots under DIAYN)."""
    if not learning:
        return [run.explore_rng.uniform(-1.0, 1.0, (t.n, t.morphology.act_dim)).astype(np.float32) for t in run.tasks]
    return [a.numpy() for a in run.learner.act([torch.from_numpy(o) for o in obs])]


def to_control_range(task: TaskEnvs, a: np.ndarray) -> np.ndarray:
    """Actions in (−1, 1) → the body's actuator ranges (the env's action space)."""
    return task.low + (a + 1.0) * 0.5 * (task.high - task.low)


def env_step(run: SACRun, learning: bool) -> list[Episode]:
    """One control step of every env: act, step, store each transition. The finished episodes."""
    obs = [t.obs.copy() for t in run.tasks]  # a batched body's obs array is rewritten in place by the step
    if run.skills is not None:
        obs = [run.skills.condition(i, o) for i, o in enumerate(obs)]
    actions = act(run, obs, learning)
    stepped = run.stepper.step([to_control_range(t, a) for t, a in zip(run.tasks, actions)])
    finished: list[Episode] = []
    for i, (next_obs, reward, terminated, _, final_obs, done) in enumerate(stepped):
        next_obs = next_obs.copy()
        for j, last in final_obs.items():  # where an episode ended: its true last observation, not the reset one
            next_obs[j] = last
        extras = {}
        if run.skills is not None:  # s′ under the transition's skill; the ended envs draw new ones after
            extras = run.skills.extras(i, next_obs, run.tasks[i].root_xy)
            next_obs = run.skills.condition(i, next_obs)
            run.skills.episodes_ended(i, sorted(final_obs), [ep.distance for ep in done])
        run.buffers[i].add(obs[i], actions[i], reward.astype(np.float32), next_obs, terminated.astype(np.float32),
                           **extras)  # fmt: skip
        finished += done
    return finished


def learn(run: SACRun, stats: dict[str, list[float]]) -> None:
    """The gradient steps this control step owes: ``n · updates_per_step`` per body, carried over when fractional."""
    run.update_debt += run.envs * run.cfg.sac.updates_per_step
    while run.update_debt >= 1.0:
        batches = [buffer.sample(run.cfg.sac.batch_size, run.sample_rng) for buffer in run.buffers]
        if run.skills is not None and run.skills.fixed is None:  # DIAYN's reward, the discriminators' step
            for name, out in zip(run.names, run.skills.relabel_and_learn(batches), strict=True):
                for k, v in out.items():
                    stats[f"{k}/{name}"].append(v)
        for name, out in zip(run.names, run.learner.update(batches), strict=True):
            if not math.isfinite(out["critic_loss"]) or not math.isfinite(out["actor_loss"]):
                last = latest_checkpoint(run.run_dir)
                raise TrainingError(
                    f"training stopped at global step {run.global_step}: a non-finite SAC loss on {name} ({out}). "
                    f"Last good checkpoint: {last or 'none written yet'}"
                )
            for k, v in out.items():
                stats[f"{k}/{name}"].append(v)
        run.update_debt -= 1.0
        run.updates += 1


def refill(run: SACRun) -> int:
    """After a resume without its buffers: fill each to ``max(learning_starts, batch_size)`` transitions
    (at most its size) under the current policy, without learning; the env steps taken per body."""
    s = run.cfg.sac
    goal = min(s.buffer_size, max(s.learning_starts, s.batch_size))
    steps = 0
    while len(run.buffers[0]) < goal:
        env_step(run, learning=True)
        steps += run.envs
    return steps


# ---------------------------------------------------------------------- saving and restoring
def _replay_path(run: SACRun, i: int, iteration: int) -> Path:
    return run.run_dir / REPLAY_DIR / f"{run.names[i]}-{iteration:07d}.npz"


def save_sac_run(run: SACRun) -> Path:
    """The checkpoint of the newest iteration, the replay buffers first (their files named by the
    iteration, so a buffer is only ever read with the checkpoint it was written with)."""
    if run.cfg.sac.save_buffer:
        for i, buffer in enumerate(run.buffers):
            buffer.save(_replay_path(run, i, run.iteration))
    state = {
        "iteration": run.iteration,
        "global_step": run.global_step,
        "config": run.cfg.to_dict(),
        "bodies": body_records(run.cfg.env, [t.morphology for t in run.tasks]),
        "policy": to_cpu(run.policy.state_dict()),
        "learner": to_cpu({k: v for k, v in run.learner.state_dict().items() if k != "actor"}),  # actor: "policy"
        "sample_rng": run.sample_rng.bit_generator.state,
        "explore_rng": run.explore_rng.bit_generator.state,
        "update_debt": run.update_debt,
        "warm": run.warm,
        "updates": run.updates,
        "replay_sizes": [len(b) for b in run.buffers],
        "skills": None if run.skills is None else run.skills.state_dict(),
        "rng": rng_state(),
        **run.episodes.state_dict(),
        "envs": [task.state_dict() for task in run.tasks],
        "train_seconds": run.seconds_before + (time.perf_counter() - run.clock),
        "world_size": 1,
    }
    path = save_checkpoint(state, run.run_dir, run.iteration, run.cfg.train.keep_checkpoints)
    keep = {_replay_path(run, i, run.iteration) for i in range(len(run.buffers))}
    for old in (run.run_dir / REPLAY_DIR).glob("*.npz") if (run.run_dir / REPLAY_DIR).is_dir() else []:
        if old not in keep:
            old.unlink(missing_ok=True)
    return path


def restore_sac_run(run: SACRun, ckpt: dict[str, Any]) -> bool:
    """Continue from ``ckpt``: weights, the learner, generators, envs, counters; the buffers where their
    files of this checkpoint are there. Whether every buffer was found."""
    check_compatible(ckpt, run.cfg, [t.morphology for t in run.tasks])
    load_policy_state(run.policy, ckpt)
    run.learner.load_state_dict({**ckpt["learner"], "actor": run.policy.state_dict()})
    run.sample_rng.bit_generator.state = ckpt["sample_rng"]
    run.explore_rng.bit_generator.state = ckpt["explore_rng"]
    run.update_debt, run.updates = float(ckpt["update_debt"]), int(ckpt["updates"])
    run.warm = bool(ckpt.get("warm", False))
    if run.skills is not None:
        run.skills.load_state_dict(ckpt["skills"])
    set_rng_state(ckpt["rng"])
    run.episodes.load_state_dict(ckpt)
    run.iteration, run.global_step = int(ckpt["iteration"]), int(ckpt["global_step"])
    run.seconds_before = float(ckpt.get("train_seconds", 0.0))
    for task, saved in zip(run.tasks, ckpt["envs"], strict=True):
        task.load_state_dict(saved)
    found = True
    for i, (buffer, size) in enumerate(zip(run.buffers, ckpt["replay_sizes"], strict=True)):
        path = _replay_path(run, i, run.iteration)
        if not path.is_file():
            found = False
            continue
        buffer.load(path)
        if len(buffer) != size:
            raise TrainingError(f"{path}: holds {len(buffer)} transitions, its checkpoint says {size}")
    if not found:  # all or none: the refill fills every body alike
        for i, buffer in enumerate(run.buffers):
            extras = {k: buffer.row_shapes[k][0] for k in buffer.fields[len(FIELDS) :]}
            run.buffers[i] = ReplayBuffer(buffer.capacity, buffer.obs_dim, buffer.act_dim, extras)
    return found


def init_sac_run(run: SACRun, init_from: str | Path) -> str:
    """Start ``run`` from another SAC or DIAYN run's weights (``--init-from``): its actor, its critics and
    their targets, and a DIAYN run's discriminators; the optimisers, buffers and counters start fresh.
    Fine-tuning a DIAYN skill on the walker's reward (``diayn.finetune_skill``) starts this way. The
    checkpoint's learner, model, sizes and bodies must be this run's. Returns the checkpoint's path."""
    ckpt = load_checkpoint(init_from)
    where, saved, now = ckpt["path"], ckpt["config"], run.cfg.to_dict()
    algo = saved.get("algo", "ppo")
    if algo != run.cfg.algo:
        raise CheckpointError(f"{where}: --init-from needs a run of algo: {run.cfg.algo}, this one is algo: {algo}")
    keys = [("model", k) for k in sorted(set(saved["model"]) | set(now["model"]))] + [("sac", "hidden")]
    keys += [("diayn", k) for k in ("skills", "prior", "hidden")] if run.cfg.algo == "diayn" else []
    diff = [f"{a}.{b}: checkpoint {saved[a].get(b)!r} vs config {now[a].get(b)!r}" for a, b in keys
            if saved[a].get(b) != now[a].get(b)]  # fmt: skip
    names = [b["name"] for b in ckpt["bodies"]]
    if names != run.names:
        diff.append(f"bodies: checkpoint {names} vs config {run.names}")
    if diff:
        raise CheckpointError(f"{where}: --init-from needs the same actor, critics and bodies ({', '.join(diff)})")
    load_policy_state(run.policy, ckpt)
    run.learner.critics.load_state_dict(ckpt["learner"]["critics"])
    run.learner.target_critics.load_state_dict(ckpt["learner"]["target_critics"])
    if run.skills is not None:
        run.skills.discriminators.load_state_dict(ckpt["skills"]["discriminators"])
    run.warm = True
    return where


# ---------------------------------------------------------------------- the loop
def metrics_row(run: SACRun, stats: dict[str, list[float]], episodes: int, times: dict[str, float],
                steps_done: int, elapsed: float, refilled: int) -> dict[str, Any]:  # fmt: skip
    """One iteration's row: counters, episode windows, each body's mean SAC figures, speed and times."""
    row: dict[str, Any] = {"global_step": run.global_step, "iteration": run.iteration}
    row.update(run.episodes.row(run.names))
    row["episodes"] = episodes
    row.update({k: finite_or_none(float(np.mean(v))) for k, v in sorted(stats.items())})
    if run.skills is not None:
        for i, name in enumerate(run.names):
            row.update({f"{k}/{name}": v for k, v in run.skills.distance_stats(i).items()})
    row["updates"] = run.updates
    row["replay_size"] = len(run.buffers[0])
    if refilled:
        row["replay_refilled"] = refilled  # env steps per body taken to refill the buffers after a resume
    row["sps"] = steps_done / elapsed
    row["time/env_s"] = times["env"]
    row["time/update_s"] = times["update"]
    row["time/total_s"] = run.seconds_before + (time.perf_counter() - run.clock)
    return row


def train_sac(
    cfg: Config, run_dir: str | Path, *, resume: bool = False, max_iterations: int | None = None,
    init_from: str | Path | None = None,
) -> TrainResult:  # fmt: skip
    """Train (or, with ``resume``, continue) the SAC run in ``run_dir``; see the module docstring."""
    if launched_world() > 1:
        raise TrainingError("algo: sac runs in one process (torchrun's data parallelism is PPO's)")
    run_dir = Path(run_dir)
    torch.set_num_threads(cfg.train.torch_threads)
    ckpt = open_run(run_dir, resume, SINGLE)
    seed_everything(cfg.train.seed)
    run = build_sac_run(cfg, run_dir)
    reset_tasks(run.tasks, cfg.train.seed * 1_000_003, 0)
    if ckpt is None and init_from is not None:  # before the run dir is made: a refused init leaves no run
        print(f"initialised from {init_sac_run(run, init_from)}: the actor, the critics and their targets"
              + (", the discriminators" if run.skills is not None else ""), file=sys.stderr)  # fmt: skip
    run_dir.mkdir(parents=True, exist_ok=True)
    metrics = MetricsLog(run_dir / "metrics.jsonl")
    refilled = 0
    if ckpt is not None:
        found = restore_sac_run(run, ckpt)
        save_config(cfg, run_dir / "config.yaml")
        metrics.truncate_after(run.global_step)
        if not found and run.global_step < run.total_steps:
            print(f"mtnerve: {run_dir / REPLAY_DIR} holds no replay buffers of checkpoint {run.iteration}: "
                  "refilling them under the current policy before learning on (the metrics row says "
                  "replay_refilled)", file=sys.stderr)  # fmt: skip
            refilled = refill(run)
    else:
        if metrics.path.exists():
            metrics.path.unlink()
        save_config(cfg, run_dir / "config.yaml")

    wb = wandb_run(cfg, run_dir)
    bar = progress(run.total_steps, run.global_step, cfg.train.progress)
    run.clock = time.perf_counter()
    row: dict[str, Any] = {}
    done_here = 0
    try:
        while run.global_step < run.total_steps and (max_iterations is None or done_here < max_iterations):
            t_iter, step_before = time.perf_counter(), run.global_step
            stats: dict[str, list[float]] = defaultdict(list)
            times = {"env": 0.0, "update": 0.0}
            episodes = 0
            for _ in range(cfg.sac.steps_per_iteration):
                if run.global_step >= run.total_steps:
                    break
                t0 = time.perf_counter()
                finished = env_step(run, learning=run.warm or run.body_steps >= cfg.sac.learning_starts)
                run.global_step += run.num_envs
                run.episodes.add(finished)
                episodes += len(finished)
                t1 = time.perf_counter()
                if run.body_steps >= cfg.sac.learning_starts and len(run.buffers[0]) >= cfg.sac.batch_size:
                    learn(run, stats)
                times["env"] += t1 - t0
                times["update"] += time.perf_counter() - t1
            run.iteration += 1
            done_here += 1
            row = metrics_row(run, stats, episodes, times, run.global_step - step_before,
                              time.perf_counter() - t_iter, refilled)  # fmt: skip
            refilled = 0
            metrics.append(row)
            if wb is not None:
                wb.log({k: v for k, v in row.items() if v is not None}, step=run.global_step)
            if run.iteration % cfg.train.checkpoint_every == 0 or run.global_step >= run.total_steps:
                save_sac_run(run)
            bar.update(run.global_step - step_before)
            bar.set_postfix_str(bar_text(row, run.names))
    finally:
        bar.close()
        run.stepper.close()
        for task in run.tasks:
            task.close()
        if wb is not None:
            wb.finish()
    if cfg.train.progress and done_here:
        print(summary_from_metrics(metrics.path, run.names, EPISODE_WINDOW), file=sys.stderr)
    return TrainResult(run_dir, run.global_step, run.iteration, row, run.policy, None)
