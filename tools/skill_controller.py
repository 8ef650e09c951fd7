#!/usr/bin/env python
"""A controller over a DIAYN run's skills on a sparse task, and SAC from scratch on the same task
(mtnerve/skill_control.py says what the task is and why).

    python tools/skill_controller.py train --checkpoint RUN --env mtnerve/Walker-Hopper-v0 --out DIR \\
        [--target -4] [--k 25] [--decisions 20000] [--seed 0]
    python tools/skill_controller.py eval --controller DIR [--episodes 100]        # success_rate=...
    python tools/sb3_sac_run.py --run-dir results/skills/sb3-reach-Hopper --reach -4 --steps 300000
    python tools/skill_controller.py eval-sb3 --run-dir results/skills/sb3-reach-Hopper [--episodes 100]

``train`` writes ``controller.pt``, ``controller.json`` and ``metrics.jsonl`` (the success share of the
last 20 episodes after each update) under ``--out``. Both ``eval`` commands run ``--episodes``
deterministic episodes (resets 0, 1, …) and end with ``success_rate=<share>``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mtnerve.skill_control import (  # noqa: E402
    ControllerSettings,
    ReachX,
    load_controller,
    make_control_env,
    save_controller,
    success_rate,
    train_controller,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("train", help="PPO over the skills of a DIAYN run")
    p.add_argument("--checkpoint", type=Path, required=True, help="a DIAYN run dir or checkpoint")
    p.add_argument("--env", required=True, help="one of its bodies' env ids")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--target", type=float, default=-4.0, help="metres along x to reach (default -4: backwards)")
    p.add_argument("--k", type=int, default=25, help="control steps per choice of skill (default 25)")
    p.add_argument("--decisions", type=int, default=20_000, help="choices in all (default 20000)")
    p.add_argument("--seed", type=int, default=0)
    for name, text in (("eval", "success rate of a trained controller"), ("eval-sb3", "success rate of an SB3 run")):
        q = sub.add_parser(name, help=text)
        q.add_argument("--controller" if name == "eval" else "--run-dir", type=Path, required=True)
        q.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.command == "train":
        settings = ControllerSettings(decisions=args.decisions, seed=args.seed)
        meta = {"checkpoint": str(args.checkpoint), "env": args.env, "target": args.target, "k": args.k,
                "settings": asdict(settings)}  # fmt: skip
        args.out.mkdir(parents=True, exist_ok=True)
        rows = args.out / "metrics.jsonl"
        rows.write_text("")

        def log(row: dict) -> None:
            with open(rows, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(f"{row['decisions']} choices: success over the last 20 episodes {row['success']}", flush=True)

        net = train_controller(lambda: make_control_env(args.checkpoint, args.env, args.target, args.k), settings, log)
        save_controller(net, args.out, meta)
        print(f"wrote {args.out / 'controller.pt'}")
        return 0
    if args.command == "eval":
        net, meta, env = load_controller(args.controller)

        def act(obs):
            with torch.no_grad():
                return int(net(torch.as_tensor(obs).unsqueeze(0))[0].probs.argmax())

        rate = success_rate(act, env, args.episodes)
        print(f"controller over skills: {meta['env']}, reach x = {meta['target']} m, k = {meta['k']}")
        print(f"success_rate={rate:.3f}")
        return 0
    import gymnasium as gym
    import yaml
    from stable_baselines3 import SAC

    import mtnerve  # noqa: F401  (registers the envs)

    cfg = yaml.safe_load((args.run_dir / "config.yaml").read_text())
    body, target = cfg["env"]["walkers"][0], cfg["task"]["reach"]
    env = ReachX(gym.make(f"mtnerve/Walker-{body}-v0", disable_env_checker=True), target)
    model = SAC.load(args.run_dir / "sb3_model.zip", device="cpu")
    rate = success_rate(lambda obs: model.predict(obs, deterministic=True)[0], env, args.episodes)
    print(f"SB3 SAC from scratch: {body}, reach x = {target} m")
    print(f"success_rate={rate:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
