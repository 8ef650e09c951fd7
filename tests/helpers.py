"""Shared test fixtures' building blocks: a tiny training config that runs in about a second."""

from __future__ import annotations

from mtnerve.config import Config, config_from_dict


def tiny_config(*overrides: str, kind: str = "nervenet", total_steps: int = 512) -> Config:
    """Two bodies (Hopper, Wolf), 2 envs each, 32 steps per env (one iteration = 128 env steps), wandb off."""
    base = {
        "model": {"kind": kind, "hidden": 16, "propagation_steps": 2, "mlp_layers": [16, 16], "value_layers": [16, 16],
                  "output_layers": [16]},
        "env": {"walkers": ["Hopper", "Wolf"], "envs_per_walker": 2},
        "ppo": {"steps_per_env": 32, "epochs": 2, "minibatch_size": 64},
        "train": {"total_steps": total_steps, "checkpoint_every": 1, "keep_checkpoints": 2, "progress": False,
                  "seed": 3},
        "wandb": {"mode": "disabled"},
    }  # fmt: skip
    return config_from_dict(base, list(overrides))
