#!/usr/bin/env python
"""SAC speed, side by side in one run: Stable-Baselines3's SAC as a client of ``mtnerve/Walker-<body>-v0``,
mtnerve's ``algo: sac`` on the same body, and a bare PyTorch SAC gradient step of the same size.

    python tools/bench_sac.py [--body Hopper] [--steps 3000] [--learning-starts 1000] [--threads 1]

Both learners take the same settings: 256-256 ReLU actor and twin critics, batch 256, lr 3e-4, γ 0.99,
τ 0.005, a 1M buffer, automatic entropy tuning, one gradient step per env step, one env, ``--threads``
torch threads. Each is timed over its learning phase only (the env steps after ``--learning-starts``
uniform random ones), so the figure is env steps per second with one update each. The bare step is
plain PyTorch (two critic ``nn.Sequential`` MLPs and their targets, the actor, stock Adam, a Polyak loop)
on random data: the arithmetic's own rate, without an env or a buffer.

The last line: ``sac_sps_ratio_vs_sb3=<ours ÷ SB3> of_bare_limit=<ours ÷ bare>``. Run it on an idle
machine (``python tools/campaign.py pause ...`` first).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import gymnasium as gym  # noqa: E402

import mtnerve  # noqa: E402, F401  (registers the envs)
from mtnerve.config import config_from_dict  # noqa: E402
from mtnerve.train import train  # noqa: E402

HIDDEN = [256, 256]
BATCH = 256


def bench_sb3(body: str, steps: int, starts: int, seed: int) -> float:
    """SB3's SAC: env steps per second after ``starts`` random steps."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.t0 = None

        def _on_step(self) -> bool:
            if self.num_timesteps == starts:
                self.t0 = time.perf_counter()
            return True

    env = gym.make(f"mtnerve/Walker-{body}-v0", disable_env_checker=True)
    model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=starts,
                batch_size=BATCH, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto",
                policy_kwargs={"net_arch": HIDDEN}, seed=seed, device="cpu", verbose=0)  # fmt: skip
    clock = Clock()
    model.learn(total_timesteps=steps, callback=clock)
    return (steps - starts) / (time.perf_counter() - clock.t0)


def bench_ours(body: str, steps: int, starts: int, seed: int, threads: int) -> float:
    """mtnerve's SAC: env steps per second over the metrics rows after ``starts``."""
    cfg = config_from_dict({
        "algo": "sac", "model": {"kind": "mlp"}, "env": {"walkers": [body], "envs_per_walker": 1},
        "sac": {"learning_starts": starts, "batch_size": BATCH, "hidden": HIDDEN, "steps_per_iteration": 250,
                "save_buffer": False},
        "train": {"total_steps": steps, "seed": seed, "torch_threads": threads, "checkpoint_every": 10**6,
                  "progress": False},
        "wandb": {"mode": "disabled"},
    })  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        train(cfg, run)
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    first = next(r for r in rows if r["global_step"] >= starts)
    last = rows[-1]
    return (last["global_step"] - first["global_step"]) / (last["time/total_s"] - first["time/total_s"])


def bare_step_rate(obs_dim: int, act_dim: int, seconds: float = 5.0) -> float:
    """Gradient steps per second of a bare SAC update of this size (twin Q + targets, actor, α, Polyak)."""

    def net(n_in: int, n_out: int) -> nn.Sequential:
        return nn.Sequential(nn.Linear(n_in, HIDDEN[0]), nn.ReLU(), nn.Linear(HIDDEN[0], HIDDEN[1]), nn.ReLU(),
                             nn.Linear(HIDDEN[1], n_out))  # fmt: skip

    q1, q2, actor = net(obs_dim + act_dim, 1), net(obs_dim + act_dim, 1), net(obs_dim, 2 * act_dim)
    t1, t2 = copy.deepcopy(q1), copy.deepcopy(q2)
    log_alpha = torch.zeros((), requires_grad=True)
    opt_q = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=3e-4)
    opt_pi = torch.optim.Adam(actor.parameters(), lr=3e-4)
    opt_a = torch.optim.Adam([log_alpha], lr=3e-4)
    s, a, r, s2, d = (torch.randn(BATCH, obs_dim), torch.rand(BATCH, act_dim) * 2 - 1, torch.randn(BATCH),
                      torch.randn(BATCH, obs_dim), torch.zeros(BATCH))  # fmt: skip

    def sample(x):
        mu, ls = actor(x).chunk(2, -1)
        u = mu + ls.clamp(-5, 2).exp() * torch.randn_like(mu)
        act = torch.tanh(u)
        logp = (-0.5 * ((u - mu) / ls.clamp(-5, 2).exp()) ** 2 - ls.clamp(-5, 2)).sum(-1)
        return act, logp - torch.log(1 - act.pow(2) + 1e-6).sum(-1)

    def step():
        with torch.no_grad():
            a2, lp2 = sample(s2)
            x2 = torch.cat([s2, a2], -1)
            y = r + 0.99 * (1 - d) * (torch.min(t1(x2), t2(x2)).squeeze(-1) - log_alpha.exp() * lp2)
        x = torch.cat([s, a], -1)
        loss_q = 0.5 * ((q1(x).squeeze(-1) - y) ** 2).mean() + 0.5 * ((q2(x).squeeze(-1) - y) ** 2).mean()
        opt_q.zero_grad()
        loss_q.backward()
        opt_q.step()
        api, lp = sample(s)
        xp = torch.cat([s, api], -1)
        loss_pi = (log_alpha.exp().detach() * lp - torch.min(q1(xp), q2(xp)).squeeze(-1)).mean()
        opt_pi.zero_grad()
        loss_pi.backward()
        opt_pi.step()
        loss_a = -(log_alpha * (lp.detach() - act_dim)).mean()
        opt_a.zero_grad()
        loss_a.backward()
        opt_a.step()
        with torch.no_grad():
            for t, q in ((t1, q1), (t2, q2)):
                for pt, p in zip(t.parameters(), q.parameters()):
                    pt.mul_(0.995).add_(p, alpha=0.005)

    for _ in range(20):
        step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--body", default="Hopper")
    p.add_argument("--steps", type=int, default=3000, help="env steps of each learner (default 3000)")
    p.add_argument("--learning-starts", type=int, default=1000, help="uniform random steps first (default 1000)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of every part (default 1)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps <= args.learning_starts:
        p.error("--steps must exceed --learning-starts: only the learning phase is timed")
    torch.set_num_threads(args.threads)
    env = gym.make(f"mtnerve/Walker-{args.body}-v0", disable_env_checker=True)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    bare = bare_step_rate(obs_dim, act_dim)
    print(f"bare SAC gradient step ({obs_dim} obs, {act_dim} actions, batch {BATCH}): {bare:.1f} per s", flush=True)
    sb3 = bench_sb3(args.body, args.steps, args.learning_starts, args.seed)
    torch.set_num_threads(args.threads)
    print(f"SB3 SAC on mtnerve/Walker-{args.body}-v0: {sb3:.1f} env steps/s", flush=True)
    ours = bench_ours(args.body, args.steps, args.learning_starts, args.seed, args.threads)
    print(f"mtnerve SAC on {args.body}: {ours:.1f} env steps/s", flush=True)
    print(f"sac_sps_ratio_vs_sb3={ours / sb3:.3f} of_bare_limit={ours / bare:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
