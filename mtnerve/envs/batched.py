"""Many environments of one body stepped as one: a ``mujoco.batch.Batch`` behind the rollout's envs.

:class:`WalkerBatch` runs ``n`` :class:`~mtnerve.envs.WalkerEnv` s of one body (each behind
gymnasium's ``TimeLimit``) with the same numbers as stepping them one by one: one
``Batch.step`` call integrates all ``n`` simulations on MuJoCo's own thread pool, outside the GIL,
and the reward, termination, observation and reset bookkeeping runs once on ``(n, ...)`` arrays
instead of once per env in Python. ``Batch`` stores each simulation as its ``mjSTATE_INTEGRATION``
row (warm start included) and is bit-identical to a loop of ``mj_step`` over one ``MjData`` per
simulation at any thread count (its documentation; ``tests/test_envs.py`` checks the whole env step
against the envs themselves). Its speed against stepping the envs one by one is in docs/benchmarks.md
(``tools/bench_envs.py``).

The envs themselves are kept: they hold each simulation's model (``mass_scale`` and
``strength_scale`` edits included), task constants and reset-noise generator, which the batch uses
as they would; their own ``MjData`` is left behind and not updated.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import mujoco
import numpy as np

try:  # MuJoCo 4.0 and later; with an older one every env steps on its own (TaskEnvs falls back)
    from mujoco.batch import Batch
except ImportError:  # pragma: no cover - the pinned environment has it
    Batch = None

from mtnerve.envs.walker_env import WalkerEnv
from mtnerve.walkers import unhealthy_rows

# Wrappers that change nothing the batch computes: gym.make adds them (the checker is off in training).
_PASSIVE_WRAPPERS = (gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker)


def batch_plan(env: gym.Env) -> tuple[WalkerEnv, int | None] | str:
    """``(the WalkerEnv, its TimeLimit's max_episode_steps or None)`` if ``env`` can run in a
    :class:`WalkerBatch` with the same numbers, else the reason it cannot (a string)."""
    if Batch is None:
        return f"mujoco {mujoco.__version__} has no mujoco.batch (MuJoCo 4.0 or later has)"
    limit: int | None = None
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.wrappers.TimeLimit):
            if limit is not None:
                return "it has two TimeLimit wrappers"
            limit = int(e._max_episode_steps)
        elif not isinstance(e, _PASSIVE_WRAPPERS):
            return f"its wrapper {type(e).__name__} may change observations, actions or rewards"
        e = e.env
    if type(e) is not WalkerEnv:
        return f"it is a {type(e).__name__}, not a WalkerEnv"
    if e.render_mode is not None:
        return "it renders"
    return e, limit


class WalkerBatch:
    """The ``n`` envs of one body as one batch of simulations (see the module docstring).

    Args:
        envs: the environments (each as made by ``gym.make``, or a bare ``WalkerEnv``); all of one
            body with the same task constants. Their models may differ in parameters (masses, gears).
        threads: MuJoCo Batch threads, the caller's included.

    Raises:
        ValueError: an env that cannot run batched (see :func:`batch_plan`), or envs of different tasks.
    """

    def __init__(self, envs: Sequence[gym.Env], threads: int = 1) -> None:
        if not envs:
            raise ValueError("WalkerBatch needs at least one env")
        if threads < 1:
            raise ValueError(f"batch threads must be at least 1, got {threads}")
        plans = [batch_plan(e) for e in envs]
        for j, plan in enumerate(plans):
            if isinstance(plan, str):
                raise ValueError(f"env {j} cannot run in a WalkerBatch: {plan}")
        self.envs: list[WalkerEnv] = [p[0] for p in plans]
        limits = {p[1] for p in plans}
        if len(limits) != 1:
            raise ValueError(f"the envs have different time limits {sorted(limits, key=str)}")
        self.max_episode_steps: int | None = limits.pop()
        first = self.envs[0]
        for j, env in enumerate(self.envs[1:], 1):
            if _task_constants(env) != _task_constants(first):
                raise ValueError(
                    f"env {j} is not the same task as env 0: {_task_constants(env)} vs {_task_constants(first)}"
                )

        self.n = len(self.envs)
        self.model = first.model
        self.batch = Batch(first.model, nsim=self.n, nthread=threads)
        self.batch.set_models([env.model for env in self.envs])
        self.qpos, self.qvel = self.batch.bind("qpos"), self.batch.bind("qvel")
        self.ctrl = self.batch.bind("ctrl")
        self.xpos = self.batch.bind("xpos")
        self.site_xpos = self.batch.bind("site_xpos") if first.model.nsite else np.zeros((self.n, 0, 3))
        # The generated bodies' extra terms (mtnerve.bodies); the walkers have neither.
        self.contact_cost_weight = first.contact_cost_weight
        contact_obs = first.morphology.contact_obs
        self.cfrc_ext = self.batch.bind("cfrc_ext") if self.contact_cost_weight or contact_obs else None
        self.forward_body = first._forward_body
        self.narrow_idx, self.narrow_half = first.reset_qpos_noise

        m = first.morphology
        self.frame_skip, self.dt = first.frame_skip, first.dt
        self.alive_bonus, self.ctrl_cost_weight = first.alive_bonus, first.ctrl_cost_weight
        self.reset_noise, self.reset_noise_kind = first.reset_noise, first.reset_noise_kind
        self.x_col, self.x_sign = m.root_x_qpos, m.root_x_sign
        # A free root's x and y in qpos: each step's last state, read before an ended episode resets.
        self.xy_cols = [m.root_x_qpos, m.root_x_qpos + 1] if m.root_kind == "free" else None
        self.root_xy = np.zeros((self.n, 2))
        self.morphology = m
        self.init_qpos, self.init_qvel = first.init_qpos, first.init_qvel
        self._unhealthy = unhealthy_rows(first.termination, first.model, m.nodes[0].body_id, m.pitch_qpos)
        self.x_start = np.zeros(self.n)
        self.x_resumed = np.full(self.n, np.nan)  # each simulation's next starting x, restored by set_state
        self.elapsed = np.zeros(self.n, dtype=np.int64)
        self.obs = np.zeros((self.n, m.obs_dim), dtype=np.float32)

    # ------------------------------------------------------------------ the env step, n at a time
    def _world_x(self) -> np.ndarray:
        """Every simulation's rewarded x ``(n,)``, a new array: the root's x joint, or the forward body's
        world x where the task names one (as :meth:`WalkerEnv.torso_x`)."""
        if self.forward_body is not None:
            return self.xpos[:, self.forward_body, 0].copy()
        return self.x_sign * self.qpos[:, self.x_col]

    def _observe(self) -> np.ndarray:
        """Every simulation's observation ``(n, obs_dim)`` float32, as ``WalkerEnv._obs``."""
        return self.morphology.observe(self.morphology.state(self.qpos, self.qvel, self.cfrc_ext))

    def reset(self, seeds: Sequence[int | None] | None = None, ids: np.ndarray | None = None) -> np.ndarray:
        """Reset simulations ``ids`` (default all) as ``env.reset(seed=...)`` does, each drawing its
        noise from its env's generator (reseeded first where a seed is given); returns ``obs``."""
        ids = np.arange(self.n) if ids is None else np.asarray(ids, dtype=np.int64)
        if seeds is not None:
            if len(seeds) != len(ids):
                raise ValueError(f"{len(seeds)} seeds for {len(ids)} simulations")
            for j, seed in zip(ids, seeds):
                gym.Env.reset(self.envs[j], seed=seed)  # the base class only (re)seeds np_random
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        n = self.reset_noise
        nq, nv = self.model.nq, self.model.nv
        for j in ids:
            rng = self.envs[j].np_random
            self.qpos[j] = self.init_qpos + rng.uniform(-n, n, nq)
            if self.reset_noise_kind == "uniform":
                self.qvel[j] = self.init_qvel + rng.uniform(-n, n, nv)
            else:
                self.qvel[j] = self.init_qvel + n * rng.standard_normal(nv)
            if len(self.narrow_idx):  # as WalkerEnv.reset: after the rest, from the same generator
                self.qpos[j, self.narrow_idx] = self.init_qpos[self.narrow_idx] + rng.uniform(
                    -self.narrow_half, self.narrow_half
                )
        self.batch.forward(ids)
        self.x_start[ids] = self._world_x()[ids]
        self.x_resumed[ids] = np.nan
        self.elapsed[ids] = 0
        self.obs[ids] = self._observe()[ids]
        return self.obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict, np.ndarray]:
        """One control step of every simulation; actions ``(n, act_dim)`` already inside the action space.

        Returns ``(obs (n, d), reward (n,), terminated (n,), truncated (n,), final_obs {j: obs},
        distance (n,))``: where an episode ended, ``obs`` holds the reset observation and
        ``final_obs`` the last one; ``distance`` is each episode's x displacement at this step."""
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != self.ctrl.shape:
            raise ValueError(f"actions have shape {a.shape}, expected {self.ctrl.shape}")
        x_before = self._world_x()  # a new array: the world x, as WalkerEnv.torso_x
        resumed = ~np.isnan(self.x_resumed)
        if resumed.any():  # the first step after set_state starts from the saved reading
            x_before[resumed] = self.x_resumed[resumed]
            self.x_resumed[:] = np.nan
        self.ctrl[:] = a
        self.batch.step(nstep=self.frame_skip)
        x_after = self._world_x()

        forward = (x_after - x_before) / self.dt
        terminated = self._unhealthy(self.qpos, self.qvel, self.xpos, self.site_xpos)
        alive = np.where(terminated, 0.0, self.alive_bonus)
        # One np.dot per row: the same sum, in the same order, as WalkerEnv.step's.
        ctrl = -self.ctrl_cost_weight * np.array([np.dot(row, row) for row in a])
        reward = forward + alive + ctrl
        if self.contact_cost_weight:  # row by row, the same sum as WalkerEnv.step's
            reward += -self.contact_cost_weight * np.array(
                [np.square(np.clip(f, -1.0, 1.0)).sum() for f in self.cfrc_ext]
            )
        distance = x_after - self.x_start
        if self.xy_cols is not None:
            self.root_xy[:] = self.qpos[:, self.xy_cols]
        self.obs[:] = self._observe()

        self.elapsed += 1
        if self.max_episode_steps is None:
            truncated = np.zeros(self.n, dtype=bool)
        else:
            truncated = self.elapsed >= self.max_episode_steps
        done = np.flatnonzero(terminated | truncated)
        final = {int(j): self.obs[j].copy() for j in done}
        if done.size:
            self.reset(ids=done)
        return self.obs, reward, terminated, truncated, final, distance

    # ------------------------------------------------------------------ exact resume
    def get_state(self, j: int) -> dict:
        """Simulation ``j`` in :meth:`WalkerEnv.get_state`'s format, plus ``elapsed`` (the TimeLimit's clock)."""
        import torch

        rng = self.envs[j].np_random.bit_generator.state
        x_now = self.x_resumed[j] if not np.isnan(self.x_resumed[j]) else self._world_x()[j]
        return {"physics": torch.from_numpy(self.batch.state[j].copy()), "x_start": float(self.x_start[j]),
                "x_now": float(x_now), "rng": rng,
                "elapsed": int(self.elapsed[j]) if self.max_episode_steps is not None else None}  # fmt: skip

    def set_state(self, j: int, state: dict) -> None:
        """Restore :meth:`get_state` (or an env's ``get_state`` with ``elapsed``) into simulation ``j``."""
        physics = state["physics"].numpy().astype(np.float64)
        if physics.shape != (self.batch.nstate,):
            raise ValueError(
                f"saved physics state has {physics.shape[0]} numbers; this body's model needs {self.batch.nstate}"
            )
        self.batch.state[j] = physics
        self.batch.forward([j])  # derived quantities from the state, and the saved x reading: as WalkerEnv.set_state
        x_now = state.get("x_now")
        self.x_resumed[j] = np.nan if x_now is None else float(x_now)
        self.x_start[j] = float(state["x_start"])
        self.envs[j].np_random.bit_generator.state = state["rng"]
        if state.get("elapsed") is not None:
            self.elapsed[j] = int(state["elapsed"])


def _task_constants(env: WalkerEnv) -> tuple:
    """What must agree between the envs of one batch (their models may differ in parameters)."""
    m = env.model
    return (env.morphology.name, env.morphology.obs_dim, env.morphology.act_dim, m.nq, m.nv, m.nu, m.nbody,
            m.nsite, env.frame_skip, env.dt, env.alive_bonus, env.ctrl_cost_weight, env.reset_noise,
            env.reset_noise_kind, env.termination, env.contact_cost_weight, env.forward_body, env.morphology.contact_obs,
            env.reset_qpos_noise[0].tolist(), env.reset_qpos_noise[1].tolist())  # fmt: skip
