"""The environments of a run: each body's envs as one group (:class:`TaskEnvs`), their threaded stepping
(:class:`EnvStepper`), and the bodies and envs a config names, built in one place (:func:`build_tasks`).

Each body's environments are one batch of MuJoCo simulations (:class:`TaskEnvs` over a
:class:`~mtnerve.envs.batched.WalkerBatch`; a plain list stepped in a loop where an env cannot
batch), reset by hand, rather than a ``gymnasium.vector.SyncVectorEnv``: the environments have
different observation shapes across bodies anyway, manual reset keeps the final observation of a
truncated episode in hand for bootstrapping without autoreset bookkeeping, and it skips the vector
env's per-step info merging (``tools/bench_training.py`` measures all three).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np
import torch

from mtnerve.bodies import body_spec
from mtnerve.envs import GENERIC_ENV_ID, env_id
from mtnerve.envs.batched import WalkerBatch, batch_plan
from mtnerve.morphology import Morphology

if TYPE_CHECKING:
    from mtnerve.config import EnvConfig


@dataclass
class Episode:
    """One finished episode, in raw (unscaled) reward."""

    task: int
    ret: float
    length: int
    distance: float


class TaskEnvs:
    """The ``n`` environments of one body, reset by hand when done.

    Stepped as one :class:`~mtnerve.envs.batched.WalkerBatch` (one MuJoCo ``Batch`` call on
    ``threads`` threads, the bookkeeping on arrays) when every env allows it, which every env that
    ``gym.make`` builds for a walker does; otherwise one after another (``batched=False`` forces
    that; ``batched=True`` raises where batching is impossible). Both give the same numbers."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], threads: int = 1, batched: bool | None = None) -> None:
        self.envs = [fn() for fn in env_fns]
        self.n = len(self.envs)
        self.morphology: Morphology = self.envs[0].unwrapped.morphology
        space = self.envs[0].action_space
        self.low, self.high = space.low.astype(np.float32), space.high.astype(np.float32)
        if batched is None:
            batched = all(not isinstance(batch_plan(env), str) for env in self.envs)
        self.batch = WalkerBatch(self.envs, threads) if batched else None
        self.obs = (
            self.batch.obs if self.batch is not None else np.zeros((self.n, self.morphology.obs_dim), dtype=np.float32)
        )
        self.ep_return = np.zeros(self.n)
        self.ep_length = np.zeros(self.n, dtype=np.int64)
        # A free root's world x and y after each step (an ended episode's last state), for DIAYN's x-y prior.
        m = self.morphology
        self.xy_cols = [m.root_x_qpos, m.root_x_qpos + 1] if m.root_kind == "free" else None
        self.root_xy = self.batch.root_xy if self.batch is not None else np.zeros((self.n, 2))

    def reset(self, seed: int) -> np.ndarray:
        if self.batch is not None:
            self.batch.reset([seed + j for j in range(self.n)])
        else:
            for j, env in enumerate(self.envs):
                self.obs[j], _ = env.reset(seed=seed + j)
        self.ep_return[:] = 0.0
        self.ep_length[:] = 0
        return self.obs

    def step(self, actions: np.ndarray, task: int):
        """actions ``(n, act_dim)`` → ``(next_obs (n, d), reward (n,), terminated (n,), truncated (n,),
        final_obs {env: obs}, finished episodes)``. ``next_obs`` holds the reset observation where an
        episode ended; its last observation is in ``final_obs``."""
        actions = self.clip(actions)
        if self.batch is None:
            return self.record(task, [self.step_env(j, actions[j]) for j in range(self.n)])
        obs, reward, terminated, truncated, final_obs, distance = self.batch.step(actions)
        self.ep_return += reward
        self.ep_length += 1
        finished = []
        for j in final_obs:  # in env order
            finished.append(Episode(task, float(self.ep_return[j]), int(self.ep_length[j]), float(distance[j])))
            self.ep_return[j], self.ep_length[j] = 0.0, 0
        return obs, reward, terminated, truncated, final_obs, finished

    def clip(self, actions: np.ndarray) -> np.ndarray:
        return np.clip(actions, self.low, self.high)

    def step_env(self, j: int, action: np.ndarray) -> tuple:
        """Step env ``j`` (unbatched envs) with an already clipped action, resetting it when its episode
        ends: ``(obs after the step or the reset, reward, terminated, truncated, info, final obs or None)``.
        Touches env ``j`` only, so different envs may step in different threads."""
        env = self.envs[j]
        obs, r, term, trunc, info = env.step(action)
        if self.xy_cols is not None:  # before a reset moves the root
            info = {**info, "root_xy": env.unwrapped.data.qpos[self.xy_cols].copy()}
        final = None
        if term or trunc:
            final = obs
            obs, _ = env.reset()
        return obs, r, term, trunc, info, final

    def record(self, task: int, results: Sequence[tuple]):
        """The bookkeeping of :meth:`step` from every env's :meth:`step_env` result, in env order."""
        reward = np.zeros(self.n, dtype=np.float64)
        terminated = np.zeros(self.n, dtype=bool)
        truncated = np.zeros(self.n, dtype=bool)
        final_obs: dict[int, np.ndarray] = {}
        finished: list[Episode] = []
        for j, (obs, r, term, trunc, info, final) in enumerate(results):
            reward[j], terminated[j], truncated[j] = r, term, trunc
            if "root_xy" in info:
                self.root_xy[j] = info["root_xy"]
            self.ep_return[j] += r
            self.ep_length[j] += 1
            if final is not None:
                final_obs[j] = final
                finished.append(
                    Episode(task, float(self.ep_return[j]), int(self.ep_length[j]), float(info.get("distance", 0.0)))
                )
                self.ep_return[j], self.ep_length[j] = 0.0, 0
            self.obs[j] = obs
        return self.obs, reward, terminated, truncated, final_obs, finished

    def state_dict(self) -> dict:
        """The envs' exact state (physics, reset generators, time-limit counters) and the running
        episodes' observations, returns and lengths, for a resume that continues bit for bit."""
        return {
            "obs": torch.from_numpy(self.obs.copy()),
            "ep_return": torch.from_numpy(self.ep_return.copy()),
            "ep_length": torch.from_numpy(self.ep_length.copy()),
            "envs": [self.batch.get_state(j) for j in range(self.n)] if self.batch is not None
            else [dict(env.unwrapped.get_state(), elapsed=_elapsed_steps(env)) for env in self.envs],
        }  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` (after :meth:`reset`, which readies the wrappers)."""
        if len(state["envs"]) != self.n or tuple(state["obs"].shape) != self.obs.shape:
            raise ValueError(
                f"saved state holds {len(state['envs'])} envs with observations {tuple(state['obs'].shape)}; "
                f"this task has {self.n} envs with {self.obs.shape}"
            )
        for j, (env, saved) in enumerate(zip(self.envs, state["envs"])):
            if self.batch is not None:
                self.batch.set_state(j, saved)
                continue
            env.unwrapped.set_state(saved)
            limit = _time_limit(env)
            if limit is not None and saved["elapsed"] is not None:
                limit._elapsed_steps = int(saved["elapsed"])
        self.obs[:] = state["obs"].numpy()
        self.ep_return[:] = state["ep_return"].numpy()
        self.ep_length[:] = state["ep_length"].numpy()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    """The TimeLimit wrapper in ``env``'s wrapper chain (``gym.make`` adds one unless
    ``max_episode_steps`` is None), or None."""
    e = env
    while not isinstance(e, gym.wrappers.TimeLimit):
        if not isinstance(e, gym.Wrapper):
            return None
        e = e.env
    return e


def _elapsed_steps(env: gym.Env) -> int | None:
    """Steps into the current episode by the TimeLimit wrapper's clock (None without one)."""
    limit = _time_limit(env)
    return None if limit is None else int(limit._elapsed_steps)


class EnvStepper:
    """Steps every env of every task once per control step.

    Batched tasks (:class:`TaskEnvs` over a ``WalkerBatch``) step themselves on MuJoCo's threads.
    The others step on ``threads`` Python threads: MuJoCo's ``mj_step`` releases the GIL, so envs
    stepped in two threads overlap their physics (Walker-Wolf envs each stepped 3000 times in their
    own thread ran 1.8× faster on 2 threads; with the hand-off at every control step of a rollout,
    40 envs stepped about 1.25× faster). Thread ``k`` takes envs ``k, k + threads, …`` of every
    unbatched task (thread 0 is the caller's); the results are recorded in env order, so the rollout
    is the same on any number of threads (``tests/test_ppo.py``)."""

    def __init__(self, tasks: Sequence[TaskEnvs], threads: int = 1) -> None:
        if threads < 1:
            raise ValueError(f"env threads must be at least 1, got {threads}")
        self.tasks = list(tasks)
        self.threads = threads
        self._pool = None
        if threads > 1 and any(task.batch is None for task in self.tasks):
            self._pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="mtnerve-env")

    def step(self, actions: Sequence[np.ndarray]) -> list[tuple]:
        """``actions[i]`` ``(n_i, act_dim_i)`` → one :meth:`TaskEnvs.step` result per task."""
        out: list[tuple | None] = [None] * len(self.tasks)
        listed = []
        for i, (task, a) in enumerate(zip(self.tasks, actions)):
            if task.batch is not None or self._pool is None:
                out[i] = task.step(a, i)
            else:
                listed.append(i)
        if not listed:
            return out
        clipped = {i: self.tasks[i].clip(actions[i]) for i in listed}

        def work(k: int) -> list[tuple]:
            return [
                self.tasks[i].step_env(j, clipped[i][j])
                for i in listed
                for j in range(k, self.tasks[i].n, self.threads)
            ]

        futures = [self._pool.submit(work, k) for k in range(1, self.threads)]
        parts = [iter(work(0))] + [iter(f.result()) for f in futures]
        for i in listed:  # back into env order: thread j % threads stepped env j
            task = self.tasks[i]
            out[i] = task.record(i, [next(parts[j % self.threads]) for j in range(task.n)])
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


# ---------------------------------------------------------------------- environments from a config
def make_env_fn(env_cfg: EnvConfig, task: int, body_nodes: bool = False) -> Callable[[], gym.Env]:
    """A constructor of one environment of task ``task`` (the checker is off: it costs per step)."""
    kwargs = dict(env_cfg.options(env_cfg.task_names()[task]), body_nodes=body_nodes)
    if task < len(env_cfg.walkers):
        name = env_id(env_cfg.walkers[task])
    else:
        name = GENERIC_ENV_ID
        kwargs["xml_file"] = env_cfg.xml_files[task - len(env_cfg.walkers)]
    return lambda: gym.make(name, disable_env_checker=True, **kwargs)


def observes_contacts(env_cfg: EnvConfig) -> bool:
    """Whether the run's bodies observe their contacts (the env option ``contact_obs``): all of them or
    none, since the node features, a graph policy's input widths and the normaliser's statistics follow it."""
    flags = {name: bool(env_cfg.options(name).get("contact_obs", False)) for name in env_cfg.task_names()}
    if len(set(flags.values())) > 1:
        raise ValueError(f"env option contact_obs must be the same for every body of a run, got {flags}")
    return any(flags.values())


def task_morphologies(env_cfg: EnvConfig, body_nodes: bool = False) -> list[Morphology]:
    """Each task's Morphology, built from its MJCF file without making an environment."""
    c = observes_contacts(env_cfg)
    out = [
        Morphology.from_xml(body_spec(w).xml_path, body_nodes=body_nodes, name=w, contact_obs=c)
        for w in env_cfg.walkers
    ]
    out += [Morphology.from_xml(x, body_nodes=body_nodes, contact_obs=c) for x in env_cfg.xml_files]
    return out


def build_tasks(
    env_cfg: EnvConfig, body_nodes: bool = False, threads: int = 1, envs: int | None = None
) -> list[TaskEnvs]:
    """The run's environments: one :class:`TaskEnvs` per body of ``env_cfg``, in task order, each of
    ``envs`` environments (by default ``env_cfg.envs_per_walker``; a rank of a data-parallel run
    holds its share), stepped on ``threads`` threads."""
    n = env_cfg.envs_per_walker if envs is None else envs
    return [TaskEnvs([make_env_fn(env_cfg, i, body_nodes)] * n, threads=threads) for i in range(env_cfg.num_tasks)]


def reset_tasks(tasks: Sequence[TaskEnvs], seed: int, first_env: int = 0) -> None:
    """Reset every env with its own seed: env ``j`` of task ``i`` of the whole run gets ``seed + 1000 i + j``;
    ``first_env`` is the run-wide index of this process's first env of each task (its rank's share)."""
    for i, task in enumerate(tasks):
        task.reset(seed=seed + 1000 * i + first_env)
