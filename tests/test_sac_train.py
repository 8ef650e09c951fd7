"""``algo: sac`` runs on the same run machinery as PPO: config, run dir, metrics, checkpoints, resume with or
without its replay buffers, ``mtnerve eval`` and ``load_policy``."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import start_and_kill

from mtnerve.checkpoint import load_checkpoint
from mtnerve.cli import main
from mtnerve.config import ConfigError, config_from_dict
from mtnerve.inference import load_policy
from mtnerve.train import train

TOTAL = 600  # two bodies, one env each: 300 control steps, 6 rows of 50


def sac_config(*overrides: str):
    return config_from_dict({
        "algo": "sac",
        "model": {"kind": "mlp"},
        "env": {"walkers": ["Hopper", "Wolf"], "envs_per_walker": 1},
        "sac": {"learning_starts": 100, "batch_size": 32, "hidden": [16, 16], "steps_per_iteration": 50,
                "buffer_size": 5000},
        "train": {"total_steps": TOTAL, "checkpoint_every": 1, "keep_checkpoints": 1, "progress": False, "seed": 2},
        "wandb": {"mode": "disabled"},
    }, list(overrides))  # fmt: skip


def rows(run: Path) -> list[dict]:
    out = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if not k.startswith("time/") and k != "sps"} for r in out]


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("sac") / "whole"
    train(sac_config(), run)
    return run


def test_a_sac_run_learns_from_its_buffers_and_logs_each_bodys_figures(whole):
    last = rows(whole)[-1]
    assert last["global_step"] == TOTAL and last["iteration"] == 6
    # learning starts at 100 env steps of each body, then one update per env step of each body
    assert last["updates"] == TOTAL // 2 - 100 + 1
    for body in ("Hopper", "Wolf"):
        assert {f"critic_loss/{body}", f"actor_loss/{body}", f"alpha/{body}", f"entropy/{body}"} <= set(last)
    assert last["alpha/Hopper"] < 1.0  # the temperature is tuned from its start at 1
    assert sorted(p.name for p in (whole / "replay").iterdir()) == ["Hopper-0000006.npz", "Wolf-0000006.npz"]


def test_a_sigkilled_sac_run_resumed_computes_what_the_uninterrupted_run_computes(whole, tmp_path):
    run = start_and_kill(sac_config(), tmp_path)
    assert load_checkpoint(run)["global_step"] < TOTAL, "the run finished before it could be killed"
    train(sac_config(), run, resume=True)
    assert rows(run) == rows(whole)
    a, b = load_checkpoint(run)["policy"], load_checkpoint(whole)["policy"]
    assert all(torch.equal(a[k], b[k]) for k in b)


def test_a_resume_without_its_buffers_refills_them_and_says_so(whole, tmp_path, capsys):
    run = tmp_path / "run"
    train(sac_config(f"train.total_steps={TOTAL // 2}"), run)
    for f in (run / "replay").iterdir():
        f.unlink()
    capsys.readouterr()
    train(sac_config(), run, resume=True)
    assert "refilling them under the current policy" in capsys.readouterr().err
    after = rows(run)[3:]
    assert after[0]["replay_refilled"] == 100 and all("replay_refilled" not in r for r in after[1:])
    assert after[-1]["global_step"] == TOTAL


def test_a_sac_checkpoint_acts_as_its_squashed_actor_and_evaluates_through_the_cli(whole, capsys):
    policy = load_policy(whole)
    hopper = policy.morphologies[0]
    obs = np.random.default_rng(0).normal(size=(4, hopper.obs_dim)).astype(np.float32)
    with torch.no_grad():
        mean, _ = policy.policy.actors[0](torch.from_numpy(obs))
    low, high = hopper.action_low, hopper.action_high
    expected = low + (np.tanh(mean.numpy()) + 1.0) * 0.5 * (high - low)
    np.testing.assert_allclose(policy.act(obs, hopper), expected, rtol=1e-5, atol=1e-6)
    assert main(["eval", "--checkpoint", str(whole), "--env", "mtnerve/Walker-Wolf-v0", "--episodes", "1",
                 "--max-steps", "30"]) == 0  # fmt: skip
    assert "return:" in capsys.readouterr().out


def test_a_config_that_mixes_the_two_learners_keys_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"ppo\.lr: a setting of algo: ppo, and this config trains algo: sac"):
        config_from_dict({"algo": "sac", "model": {"kind": "mlp"}, "ppo": {"lr": 1e-3}})
    with pytest.raises(ConfigError, match=r"sac\.batch_size: a setting of algo: sac, and this config trains algo: ppo"):
        config_from_dict({"sac": {"batch_size": 64}})
    with pytest.raises(ConfigError, match=r"algo: must be one of \['ppo', 'sac', 'diayn'\]"):
        config_from_dict({"algo": "td3"})


def test_a_ppo_config_is_stored_as_before_there_was_a_second_learner():
    d = config_from_dict({}).to_dict()
    assert "algo" not in d and "sac" not in d and "ppo" in d
    d = sac_config().to_dict()
    assert d["algo"] == "sac" and "ppo" not in d and d["sac"]["batch_size"] == 32


def test_a_graph_actor_trains_over_two_bodies_and_its_checkpoint_drives_a_body_it_never_saw(tmp_path, capsys):
    small = {"kind": "nervenet", "hidden": 16, "propagation_steps": 2, "output_layers": [16], "log_std": "state"}
    cfg = sac_config(*(f"model.{k}={v}" for k, v in small.items() if k != "output_layers"), "model.output_layers=[16]")
    run = tmp_path / "graph"
    train(cfg, run)
    assert rows(run)[-1]["updates"] > 0 and {"entropy/Hopper", "entropy/Wolf"} <= set(rows(run)[-1])
    policy = load_policy(run)
    assert policy.supports_unseen_bodies
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(run), "--env", "mtnerve/Walker-Horse-v0", "--episodes", "1",
                 "--max-steps", "30"]) == 0  # fmt: skip
    assert "return:" in capsys.readouterr().out


def test_a_graph_actor_needs_its_state_dependent_log_std_and_ppo_refuses_one():
    with pytest.raises(ConfigError, match=r"model\.log_std: a graph actor of algo: sac needs 'state'"):
        sac_config("model.kind=nervenet")
    with pytest.raises(ConfigError, match=r"model\.log_std: 'state' is SAC's actor"):
        config_from_dict({"model": {"log_std": "state"}})


def test_the_graph_critic_reads_each_joints_action_and_trains_with_a_graph_actor(tmp_path):
    """``sac.critic: graph``: twin graph networks whose Q moves with every actuator's action (each action is
    an input of its joint's node), differing twins, and a SAC run over two bodies that trains them."""
    from mtnerve.envs.group import task_morphologies
    from mtnerve.sac.policy import GraphTwinQ

    graph = ["model.kind=nervenet", "model.log_std=state", "model.hidden=16", "model.propagation_steps=2"]
    cfg = sac_config(*graph, "sac.critic=graph")
    bodies = task_morphologies(cfg.env)
    torch.manual_seed(0)
    critic = GraphTwinQ(cfg, bodies)
    obs = [torch.randn(3, m.obs_dim) for m in bodies]
    action = [torch.zeros(3, m.act_dim, requires_grad=True) for m in bodies]
    q = critic(obs, action)
    assert [tuple(x.shape) for x in q] == [(2, 3), (2, 3)] and not torch.allclose(q[0][0], q[0][1])
    sum(x.sum() for x in q).backward()
    assert all((a.grad.abs() > 0).all() for a in action)  # every actuator of every sample
    run = tmp_path / "graph-critic"
    train(cfg, run)
    assert rows(run)[-1]["updates"] > 0
    with pytest.raises(ConfigError, match=r"sac\.critic: 'graph' is a graph model's critic"):
        sac_config("sac.critic=graph")
