"""Control steps per second of each walker environment against raw ``mujoco.mj_step`` on the same model.

Both run in this one process, interleaved over several rounds (the machine is shared and noisy, so
the ratio is the figure to trust, not the absolute rate). The environment is the registered one from
``gym.make`` (with its TimeLimit wrapper), stepped with pre-drawn random actions and reset on episode
end; raw is ``frame_skip`` calls of ``mj_step`` per control step with the same actions, reset at the
same steps to the same states by raw MuJoCo calls, so both step the same trajectory and the ratio is
the env's own overhead. Raw without the resets (the baseline of earlier stops, whose body falls once
and lies on the floor) is printed beside it; the two came out within the noise of each other.

Also times gymnasium's ``Walker2d-v5`` the same way (the env on SB3's side of ``bench_training.py``),
so the per-step cost of the two sides' simulators can be compared, and the rollout's env stepping
(8 envs of every walker per control step as in the multi-task configs), interleaved: each walker's
envs as a plain list (:class:`mtnerve.envs.group.EnvStepper` on 1 and 2 Python threads) and as one
:class:`mtnerve.envs.batched.WalkerBatch` (on 1 and 2 MuJoCo threads).

Last line: ``env_over_raw=<lowest ratio over the five walkers>``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import mujoco
import numpy as np

import mtnerve


def env_rate(env: gym.Env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)


def reset_schedule(env: gym.Env, actions: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The resets of :func:`env_rate`'s episode run (deterministic from ``seed=0``): ``(control steps
    before it, qpos, qvel)`` for the first state and every reset after an episode ended."""
    inner = env.unwrapped
    env.reset(seed=0)
    out = [(0, inner.data.qpos.copy(), inner.data.qvel.copy())]
    for i, a in enumerate(actions):
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
            out.append((i + 1, inner.data.qpos.copy(), inner.data.qvel.copy()))
    return out


def raw_rate(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    actions: np.ndarray,
    frame_skip: int,
    resets: list[tuple[int, np.ndarray, np.ndarray]] | None = None,
) -> float:
    """``frame_skip`` raw ``mj_step`` calls per action. With ``resets`` (from :func:`reset_schedule`) the
    state is put back at the same steps to the same states, as raw MuJoCo calls (``mj_resetData``,
    ``qpos``/``qvel``, ``mj_forward``): the physics of the env's own trajectory, which it repeats
    exactly (the same final ``qpos``, checked ad hoc for Hopper over 3000 steps and 136 episodes)."""
    at = {i: (q, v) for i, q, v in resets} if resets is not None else {}
    mujoco.mj_resetData(model, data)
    t0 = time.perf_counter()
    for i, a in enumerate(actions):
        if i in at:
            mujoco.mj_resetData(model, data)
            data.qpos[:], data.qvel[:] = at[i]
            mujoco.mj_forward(model, data)
        data.ctrl[:] = a
        for _ in range(frame_skip):
            mujoco.mj_step(model, data)
    return len(actions) / (time.perf_counter() - t0)


def stepper_rates(steps: int, rounds: int, envs_per_walker: int = 8) -> dict[str, float]:
    """Env steps/s of the rollout's env stepping over every walker's ``envs_per_walker`` envs
    (median of interleaved rounds): :class:`TaskEnvs` as a plain list of envs (EnvStepper on 1 and
    on 2 Python threads) and as one ``WalkerBatch`` per walker (on 1 and on 2 MuJoCo threads)."""
    from mtnerve.envs.group import EnvStepper, TaskEnvs

    def make(batched: bool, threads: int) -> list[TaskEnvs]:
        tasks = [TaskEnvs([lambda w=w: gym.make(mtnerve.env_id(w), disable_env_checker=True)] * envs_per_walker,
                          threads=threads, batched=batched) for w in mtnerve.WALKERS]  # fmt: skip
        for i, task in enumerate(tasks):
            task.reset(seed=10 * i)
        return tasks

    rng = np.random.default_rng(0)
    variants = {
        "list, 1 thread": EnvStepper(make(False, 1), 1),
        "list, 2 threads": EnvStepper(make(False, 1), 2),
        "batch, 1 thread": EnvStepper(make(True, 1), 1),
        "batch, 2 threads": EnvStepper(make(True, 2), 1),
    }
    tasks = next(iter(variants.values())).tasks
    actions = [
        [rng.uniform(-1, 1, (t.n, t.morphology.act_dim)).astype(np.float32) for t in tasks] for _ in range(steps)
    ]
    rates: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(rounds):
        for k, stepper in variants.items():
            t0 = time.perf_counter()
            for a in actions:
                stepper.step(a)
            rates[k].append(steps * sum(t.n for t in tasks) / (time.perf_counter() - t0))
    for stepper in variants.values():
        stepper.close()
        for task in stepper.tasks:
            task.close()
    return {k: statistics.median(v) for k, v in rates.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000, help="control steps per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the median is reported")
    args = parser.parse_args()

    rows = []
    for walker in mtnerve.WALKERS:
        env = gym.make(mtnerve.env_id(walker))
        inner = env.unwrapped
        model = mujoco.MjModel.from_xml_path(str(mtnerve.WALKER_SPECS[walker].xml_path))
        data = mujoco.MjData(model)
        actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, inner.action_space.shape[0])).astype(np.float32)
        resets = reset_schedule(env, actions)
        env_rate(env, actions[:200])  # warm-up
        envs, raws, lying = [], [], []
        for _ in range(args.rounds):
            envs.append(env_rate(env, actions))
            raws.append(raw_rate(model, data, actions, inner.frame_skip, resets))
            lying.append(raw_rate(model, data, actions, inner.frame_skip))
        e, r, r0 = statistics.median(envs), statistics.median(raws), statistics.median(lying)
        rows.append((walker, e, r, e / r, r0, len(resets) - 1))
        env.close()

    print(f"{'walker':<14}{'env steps/s':>14}{'raw steps/s':>14}{'env/raw':>10}{'episodes':>10}"
          f"{'raw, no resets':>16}{'env/that':>10}")  # fmt: skip
    for walker, e, r, ratio, r0, episodes in rows:
        print(f"{walker:<14}{e:>14.0f}{r:>14.0f}{ratio:>10.2f}{episodes:>10d}{r0:>16.0f}{e / r0:>10.2f}")
    print(
        "(raw = mj_step calls per second / frame skip 4: same model, same actions, one process, reset at the env's "
        "steps to the env's states; 'no resets': the body falls once and lies there)"
    )
    ref = gym.make("Walker2d-v5")
    actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, ref.action_space.shape[0])).astype(np.float32)
    env_rate(ref, actions[:200])  # warm-up
    ref_rate = statistics.median(env_rate(ref, actions) for _ in range(args.rounds))
    ref.close()
    per_step = "  ".join(f"{walker} {1e6 / e:.0f}" for walker, e, *_ in rows)
    print(
        f"µs per control step: {per_step}  |  gymnasium Walker2d-v5 (SB3's side of bench_training) {1e6 / ref_rate:.0f}"
    )
    rates = stepper_rates(max(args.steps // 10, 50), args.rounds)
    base = rates["list, 1 thread"]
    shown = ", ".join(f"{k} {v:.0f} ({v / base:.2f}x)" for k, v in rates.items())
    print(f"rollout env stepping, 8 envs x 5 walkers per control step, env steps/s: {shown}")
    print(f"env_over_raw={min(row[3] for row in rows):.2f}")


if __name__ == "__main__":
    main()
