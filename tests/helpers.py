"""Building blocks shared by the tests: tiny training configs that run in about a second, a hostile checkpoint,
and the marker of tests that need MuJoCo's batch of simulations."""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import pytest
import torch

from mtnerve.config import Config, config_from_dict
from mtnerve.envs.batched import Batch
from mtnerve.models.config import MLP_KINDS

# mujoco.batch came with MuJoCo 4; on MuJoCo 3 the rollout steps its envs one by one (same numbers).
needs_batch = pytest.mark.skipif(
    Batch is None, reason=f"mujoco {mujoco.__version__} has no mujoco.batch (MuJoCo 4 has)"
)


def small_model(kind: str) -> dict:
    """Small sizes for ``kind``: only the options its model reads (others would warn that they do nothing)."""
    if kind in MLP_KINDS:
        return {"kind": kind, "mlp_layers": [16, 16]}
    if kind == "transformer":
        return {"kind": kind, "hidden": 16, "attention_layers": 2, "attention_ff": 32, "value_layers": [16, 16],
                "output_layers": [16]}  # fmt: skip
    return {"kind": kind, "hidden": 16, "propagation_steps": 1 if kind == "treenet" else 2, "value_layers": [16, 16],
            "output_layers": [16]}  # fmt: skip


def tiny_config(*overrides: str, kind: str = "nervenet", total_steps: int = 512) -> Config:
    """Two bodies (Hopper, Wolf), 2 envs each, 32 steps per env (one iteration = 128 env steps), wandb off."""
    base = {
        "model": small_model(kind),
        "env": {"walkers": ["Hopper", "Wolf"], "envs_per_walker": 2},
        "ppo": {"steps_per_env": 32, "epochs": 2, "minibatch_size": 64},
        "train": {"total_steps": total_steps, "checkpoint_every": 1, "keep_checkpoints": 2, "progress": False,
                  "seed": 3},
        "wandb": {"mode": "disabled"},
    }  # fmt: skip
    return config_from_dict(base, list(overrides))


def one_env_config(
    kind: str = "nervenet", walkers: tuple[str, ...] = ("Hopper", "Wolf"), total_steps: int = 64, seed: int = 1
) -> Config:
    """One env per walker, 32-step iterations with one epoch: checkpoints for loading and evaluation tests."""
    return config_from_dict({
        "model": small_model(kind),
        "env": {"walkers": list(walkers), "envs_per_walker": 1},
        "ppo": {"steps_per_env": 32, "epochs": 1, "minibatch_size": 32},
        "train": {"total_steps": total_steps, "checkpoint_every": 1, "progress": False, "seed": seed},
        "wandb": {"mode": "disabled"},
    })  # fmt: skip


class RunsCode:
    """Unpickling this runs a shell command that creates ``marker``: the payload of a hostile checkpoint."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def write_hostile_checkpoint(path: Path, marker: Path, key: str = "policy") -> None:
    """A file that looks like an mtnerve checkpoint but carries code (plain ``torch.save``, no weights_only)."""
    torch.save({"format": "mtnerve-checkpoint", "version": 1, key: RunsCode(marker)}, path)


def whole_and_resumed(cfg: Config, tmp_path: Path):
    """``cfg`` trained in one go (``tmp_path/whole``) and stopped after 2 iterations then resumed
    (``tmp_path/part``); returns both TrainResults, and checks their weights are bit for bit equal."""
    from mtnerve.rundir import resume_config
    from mtnerve.train import train

    whole = train(cfg, tmp_path / "whole")
    part = tmp_path / "part"
    train(cfg, part, max_iterations=2)
    resumed = train(resume_config(part), part, resume=True)
    for (name, a), b in zip(whole.policy.state_dict().items(), resumed.policy.state_dict().values()):
        assert torch.equal(a, b), name
    return whole, resumed


def start_and_kill(cfg, tmp_path, after: str = "ckpt_0000003.pt", timeout: float = 120.0):
    """Train ``cfg`` with ``mtnerve train`` in a subprocess, SIGKILL it once checkpoint ``after`` exists,
    and return the run dir (what the SIGKILL resume tests of SAC and DIAYN start from)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from mtnerve.checkpoint import latest_checkpoint
    from mtnerve.config import save_config

    save_config(cfg, tmp_path / "killed.yaml")
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "mtnerve", "train", "--config", str(tmp_path / "killed.yaml"), "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, env={**os.environ, "WANDB_MODE": "disabled"}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        ckpt = latest_checkpoint(run)
        if ckpt is not None and ckpt.name >= after:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    return run
