"""Control steps per second of each walker environment against raw ``mujoco.mj_step`` on the same model.

Both run in this one process, interleaved over several rounds (the machine is shared and noisy, so
the ratio is the figure to trust, not the absolute rate). The environment is the registered one from
``gym.make`` (with its TimeLimit wrapper), stepped with pre-drawn random actions and reset on episode
end; raw is ``frame_skip`` calls of ``mj_step`` per control step with the same actions.

Also times gymnasium's ``Walker2d-v5`` the same way (the env on SB3's side of ``bench_training.py``),
so the per-step cost of the two sides' simulators can be compared, and the rollout's env stepping
(:class:`mtnerve.ppo.rollout.EnvStepper`, 8 envs of every walker per control step as in the multi-task
configs) on 1 and on 2 threads, interleaved.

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


def raw_rate(model: mujoco.MjModel, data: mujoco.MjData, actions: np.ndarray, frame_skip: int) -> float:
    mujoco.mj_resetData(model, data)
    t0 = time.perf_counter()
    for a in actions:
        data.ctrl[:] = a
        for _ in range(frame_skip):
            mujoco.mj_step(model, data)
    return len(actions) / (time.perf_counter() - t0)


def stepper_rates(threads: tuple[int, ...], steps: int, rounds: int, envs_per_walker: int = 8) -> dict[int, float]:
    """Env steps/s of EnvStepper over every walker's ``envs_per_walker`` envs, per thread count (median)."""
    from mtnerve.ppo.rollout import EnvStepper, TaskEnvs

    tasks = [TaskEnvs([lambda w=w: gym.make(mtnerve.env_id(w), disable_env_checker=True)] * envs_per_walker) for w in mtnerve.WALKERS]
    for i, task in enumerate(tasks):
        task.reset(seed=10 * i)
    rng = np.random.default_rng(0)
    actions = [[rng.uniform(-1, 1, (t.n, t.morphology.act_dim)).astype(np.float32) for t in tasks] for _ in range(steps)]
    steppers = {k: EnvStepper(tasks, k) for k in threads}
    rates: dict[int, list[float]] = {k: [] for k in threads}
    for _ in range(rounds):
        for k, stepper in steppers.items():
            t0 = time.perf_counter()
            for a in actions:
                stepper.step(a)
            rates[k].append(steps * sum(t.n for t in tasks) / (time.perf_counter() - t0))
    for stepper in steppers.values():
        stepper.close()
    for task in tasks:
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
        env_rate(env, actions[:200])  # warm-up
        envs, raws = [], []
        for _ in range(args.rounds):
            envs.append(env_rate(env, actions))
            raws.append(raw_rate(model, data, actions, inner.frame_skip))
        e, r = statistics.median(envs), statistics.median(raws)
        rows.append((walker, e, r, e / r))
        env.close()

    print(f"{'walker':<14}{'env steps/s':>14}{'raw steps/s':>14}{'env/raw':>10}")
    for walker, e, r, ratio in rows:
        print(f"{walker:<14}{e:>14.0f}{r:>14.0f}{ratio:>10.2f}")
    print("(raw = mj_step calls per second / frame skip 4, same model, same actions, one process)")
    ref = gym.make("Walker2d-v5")
    actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, ref.action_space.shape[0])).astype(np.float32)
    env_rate(ref, actions[:200])  # warm-up
    ref_rate = statistics.median(env_rate(ref, actions) for _ in range(args.rounds))
    ref.close()
    per_step = "  ".join(f"{walker} {1e6 / e:.0f}" for walker, e, _, _ in rows)
    print(f"µs per control step: {per_step}  |  gymnasium Walker2d-v5 (SB3's side of bench_training) {1e6 / ref_rate:.0f}")
    threaded = stepper_rates((1, 2), max(args.steps // 10, 50), args.rounds)
    print(f"rollout env stepping, 8 envs x 5 walkers per control step (EnvStepper): 1 thread {threaded[1]:.0f} env steps/s, "
          f"2 threads {threaded[2]:.0f} ({threaded[2] / threaded[1]:.2f}x)")  # fmt: skip
    print(f"env_over_raw={min(row[3] for row in rows):.2f}")


if __name__ == "__main__":
    main()
