"""A user's own body (docs/custom-bodies.md): per-body env options from the config and `mtnerve eval`,
the upright fall rule of a free-floating root, and the shipped Ant example config."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from helpers import small_model

import mtnerve  # noqa: F401  (registers the env ids)
from mtnerve.config import ConfigError, config_from_dict, load_config, resolve_asset
from mtnerve.envs.group import make_env_fn
from mtnerve.evaluate import add_eval_arguments, parse_env_options, run_eval
from mtnerve.train import train
from mtnerve.walkers import TerminationRule, unhealthy_check, unhealthy_rows

REPO = Path(__file__).resolve().parent.parent
ANT = resolve_asset("gymnasium:ant.xml")
ANT_RULE = {"torso_z_range": [0.2, 1.0], "min_root_up": 0.0}


def mixed_config(**env) -> dict:
    return {
        "model": small_model("nervenet"),
        "env": {"walkers": ["Hopper"], "xml_files": [ANT], "envs_per_walker": 1, **env},
        "ppo": {"steps_per_env": 32, "epochs": 1, "minibatch_size": 32},
        "train": {"total_steps": 64, "checkpoint_every": 1, "progress": False, "seed": 0},
        "wandb": {"mode": "disabled"},
    }


def test_the_gymnasium_prefix_names_gymnasiums_own_asset():
    assert Path(ANT).is_file() and Path(ANT).parent.name == "assets"
    assert resolve_asset("my/robot.xml") == "my/robot.xml"
    cfg = config_from_dict(mixed_config() | {"env": {"walkers": [], "xml_files": ["gymnasium:ant.xml"]}})
    assert cfg.env.xml_files == [ANT]


def test_body_options_reach_only_the_body_they_name():
    """``env.body_kwargs.ant`` changes the Ant's control step and rule; Hopper, trained beside it, keeps its own."""
    cfg = config_from_dict(mixed_config(body_kwargs={"ant": {"frame_skip": 5, "termination": ANT_RULE}}))
    hopper, ant = (make_env_fn(cfg.env, i)().unwrapped for i in range(2))
    assert ant.dt == pytest.approx(0.05) and ant.termination == TerminationRule(
        torso_z_range=(0.2, 1.0), min_root_up=0.0
    )
    reference = gym.make("mtnerve/Walker-Hopper-v0").unwrapped
    assert hopper.dt == reference.dt and hopper.termination == reference.termination
    plain = config_from_dict(mixed_config())
    assert make_env_fn(plain.env, 1)().unwrapped.dt == pytest.approx(0.04)  # ant.xml's 0.01 s x the default 4


@pytest.mark.parametrize(
    ("env", "match"),
    [
        ({"body_kwargs": {"Ant": {"frame_skip": 5}}}, r"env.body_kwargs.Ant: names no body of the run; its bodies are \['Hopper', 'ant'\]"),
        ({"body_kwargs": {"ant": {"frameskip": 5}}}, r"env.body_kwargs.ant.frameskip: not an environment option"),
        ({"body_kwargs": {"ant": {"termination": {"healthy_z": [0.2, 1]}}}}, r"env.body_kwargs.ant.termination.healthy_z: not a termination rule field"),
        ({"env_kwargs": {"termination": 0.2}}, r"env.env_kwargs.termination: expected a mapping"),
    ],
)  # fmt: skip
def test_bad_body_options_are_refused_naming_the_key(env, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(mixed_config(**env))


def test_the_upright_rule_reads_the_roots_tilt_as_mujoco_does():
    """``min_root_up`` from the free joint's quaternion equals MuJoCo's own rotation (the root's xmat zz
    entry) on random orientations, and the batch's and the single env's tests agree on every state."""
    env = gym.make("mtnerve/Walker-v0", xml_file=ANT, termination=ANT_RULE).unwrapped
    m, d = env.model, env.data
    root = env.morphology.nodes[0].body_id
    rows = unhealthy_rows(env.termination, m, root, None)
    one = unhealthy_check(env.termination, m, root, None)
    rng = np.random.default_rng(0)
    states, expected = [], []
    for _ in range(200):
        mujoco.mj_resetData(m, d)
        d.qpos[2] = rng.uniform(0.3, 0.9)  # inside the height range: only the tilt decides
        d.qpos[3:7] = rng.normal(size=4) * rng.uniform(0.5, 2.0)  # not unit length: the rule normalises
        mujoco.mj_forward(m, d)
        states.append((d.qpos.copy(), d.qvel.copy(), d.xpos.copy(), d.site_xpos.copy()))
        expected.append(bool(d.xmat[root, 8] <= 0.0))
        assert one(d) == expected[-1]
    assert rows(*(np.stack(parts) for parts in zip(*states))).tolist() == expected
    assert 0 < sum(expected) < len(expected)


def test_the_upright_rule_and_the_contact_cost_refuse_bodies_they_cannot_read():
    with pytest.raises(ValueError, match="min_root_up needs a free-floating root"):
        gym.make("mtnerve/Walker-v0", xml_file=resolve_asset("gymnasium:hopper.xml"), termination={"min_root_up": 0.0})
    with pytest.raises(ValueError, match="contact_cost needs the contact forces cfrc_ext"):
        gym.make("mtnerve/Walker-v0", xml_file=ANT, contact_cost=5e-4)


def test_a_flipped_ant_ends_its_episode_and_a_standing_one_does_not():
    env = gym.make("mtnerve/Walker-v0", xml_file=ANT, frame_skip=5, termination=ANT_RULE)
    env.reset(seed=0)
    for _ in range(20):  # no torque: the Ant settles on its legs
        _, _, terminated, _, _ = env.step(np.zeros(8, np.float32))
        assert not terminated
    u = env.unwrapped
    u.data.qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # upside down (180 degrees about x), at a healthy height
    u.data.qpos[2] = 0.5
    _, reward, terminated, _, _ = env.step(np.zeros(8, np.float32))
    assert terminated and reward < 1.0  # no alive bonus once fallen


def test_env_options_parse_nested_yaml_values():
    got = parse_env_options(["frame_skip=5", "termination.torso_z_range=[0.2, 1.0]", "termination.min_root_up=0"])
    assert got == {"frame_skip": 5, "termination": {"torso_z_range": [0.2, 1.0], "min_root_up": 0}}
    with pytest.raises(ConfigError, match="an override must look like"):
        parse_env_options(["frame_skip"])


def eval_json(capsys, *argv: str) -> dict:
    args = add_eval_arguments(argparse.ArgumentParser()).parse_args([*argv, "--json"])
    assert run_eval(args) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_applies_the_runs_body_options_and_the_command_lines_over_them(tmp_path, capsys):
    """A run trained with the Ant's options evaluates under them on the same file; ``--env-option``
    overrides one; a bad one is refused with the option's name."""
    cfg = config_from_dict(mixed_config(body_kwargs={"ant": {"frame_skip": 5, "termination": ANT_RULE}}))
    train(cfg, tmp_path / "run")
    ckpt = str(tmp_path / "run")
    common = ("--checkpoint", ckpt, "--xml", ANT, "--episodes", "1", "--max-steps", "3")
    assert eval_json(capsys, *common)["dt"] == pytest.approx(0.05)
    assert eval_json(capsys, *common, "--env-option", "frame_skip=2")["dt"] == pytest.approx(0.02)
    assert eval_json(capsys, "--checkpoint", ckpt, "--env", "mtnerve/Walker-Hopper-v0", "--episodes", "1",
                     "--max-steps", "3")["dt"] == pytest.approx(0.008)  # fmt: skip
    args = add_eval_arguments(argparse.ArgumentParser()).parse_args([*common, "--env-option", "frameskip=2"])
    assert run_eval(args) == 2
    assert "--env-option.frameskip: not an environment option" in capsys.readouterr().err


def test_the_shipped_ant_example_loads_with_gymnasiums_ant_and_its_rule():
    cfg = load_config(REPO / "configs" / "examples" / "ant_nervenet.yaml")
    assert cfg.env.xml_files == [ANT] and cfg.env.walkers == []
    env = make_env_fn(cfg.env, 0)().unwrapped
    assert env.dt == pytest.approx(0.05) and env.ctrl_cost_weight == 0.5
    assert env.termination == TerminationRule(torso_z_range=(0.2, 1.0), min_root_up=0.0)
