#!/usr/bin/env python
"""The peer of SAC's learning check: Stable-Baselines3's SAC on an mtnerve walker, written as a run
directory that ``tools/plot_runs.py`` reads beside mtnerve's own SAC runs.

    python tools/sb3_sac_run.py --run-dir results/sac/sb3-Hopper [--body Hopper] [--steps 300000] [--seed 0]

The settings are those of ``configs/sac_single.yaml`` (and SB3's defaults): 256-256 ReLU networks, batch
256, lr 3e-4, γ 0.99, τ 0.005, a 1M buffer, 10k uniform random steps first, one update per env step,
α tuned towards −|A|, one env, one torch thread. Every 1000 env steps a row goes to ``metrics.jsonl``
(``global_step``, ``return/<body>``, ``length/<body>``, ``distance/<body>``: each the mean of the last 10
finished episodes, as mtnerve logs them), ``config.yaml`` names the model as ``sb3_sac``, and every
``--save-every`` steps the model and its replay buffer are saved (``sb3_model.zip``,
``sb3_replay.pkl``, ignored by git), so that rerunning the same command continues the run from the
last save (its episode window and env start afresh; the buffer file is SB3's pickle: load only your
own). ``finished.json`` marks the end.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import deque
from pathlib import Path

import torch
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import gymnasium as gym  # noqa: E402

import mtnerve  # noqa: E402, F401  (registers the envs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--body", default="Hopper")
    p.add_argument("--steps", type=int, default=300_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int, default=20_000)
    p.add_argument("--reach", type=float, metavar="X",
                   help="train on the sparse task of mtnerve/skill_control.py instead: reach x = X m (1 on arrival)")  # fmt: skip
    args = p.parse_args(argv)
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    run = args.run_dir
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.yaml").write_text(yaml.safe_dump({
        "model": {"kind": "sb3_sac"}, "env": {"walkers": [args.body], "envs_per_walker": 1},
        "train": {"total_steps": args.steps, "seed": args.seed},
        **({"task": {"reach": args.reach}} if args.reach is not None else {}),
    }))  # fmt: skip
    env = gym.make(f"mtnerve/Walker-{args.body}-v0", disable_env_checker=True)
    if args.reach is not None:
        from mtnerve.skill_control import ReachX

        env = ReachX(env, args.reach)
    model_file, replay_file = run / "sb3_model.zip", run / "sb3_replay.pkl"
    if model_file.is_file():
        model = SAC.load(model_file, env=env, device="cpu")
        if replay_file.is_file():
            model.load_replay_buffer(replay_file)
        print(f"sb3_sac_run: continuing at {model.num_timesteps} steps", file=sys.stderr)
    else:
        model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=10_000,
                    batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto",
                    policy_kwargs={"net_arch": [256, 256]}, seed=args.seed, device="cpu", verbose=0)  # fmt: skip
    done_before = model.num_timesteps
    metrics = run / "metrics.jsonl"
    if metrics.is_file():  # keep the rows up to the saved model's step: the rest are recomputed
        kept = [line for line in metrics.read_text().splitlines() if json.loads(line)["global_step"] <= done_before]
        metrics.write_text("".join(k + "\n" for k in kept))
    body = args.body

    class Log(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.returns, self.lengths, self.distances = deque(maxlen=10), deque(maxlen=10), deque(maxlen=10)
            self.ret, self.length = 0.0, 0

        def _on_step(self) -> bool:
            self.ret += float(self.locals["rewards"][0])
            self.length += 1
            if self.locals["dones"][0]:
                info = self.locals["infos"][0]
                self.returns.append(self.ret)
                self.lengths.append(self.length)
                self.distances.append(float(info.get("distance", 0.0)))
                self.ret, self.length = 0.0, 0
            t = self.num_timesteps
            if t % 1000 == 0 and self.returns:
                row = {"global_step": t, f"return/{body}": sum(self.returns) / len(self.returns),
                       f"length/{body}": sum(self.lengths) / len(self.lengths),
                       f"distance/{body}": sum(self.distances) / len(self.distances)}  # fmt: skip
                with open(metrics, "a") as f:
                    f.write(json.dumps(row) + "\n")
            if t % args.save_every == 0:
                model.save(model_file)
                model.save_replay_buffer(replay_file)
            return True

    left = args.steps - done_before
    if left > 0:
        model.learn(total_timesteps=left, callback=Log(), reset_num_timesteps=False)
        model.save(model_file)
    (run / "finished.json").write_text(json.dumps({"global_step": model.num_timesteps}) + "\n")
    print(f"sb3_sac_run: {model.num_timesteps} steps in {run}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
