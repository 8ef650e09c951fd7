"""The controller over skills (mtnerve/skill_control.py): the sparse task's reward, a choice running its
skill for k steps, and a trained controller's round trip and success rate."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from mtnerve.config import config_from_dict
from mtnerve.skill_control import (
    ControllerSettings,
    ReachX,
    load_controller,
    make_control_env,
    save_controller,
    success_rate,
    train_controller,
)
from mtnerve.train import train


@pytest.fixture(scope="module")
def diayn_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("control") / "diayn"
    train(config_from_dict({
        "algo": "diayn", "model": {"kind": "mlp"}, "env": {"walkers": ["Hopper"], "envs_per_walker": 1},
        "sac": {"learning_starts": 64, "batch_size": 32, "hidden": [16], "steps_per_iteration": 64, "buffer_size": 1000},
        "diayn": {"skills": 3, "hidden": [16]},
        "train": {"total_steps": 128, "progress": False, "checkpoint_every": 1}, "wandb": {"mode": "disabled"},
    }), run)  # fmt: skip
    return run


@pytest.mark.parametrize("target", [-1e-4, 1e-4])
def test_the_sparse_task_pays_one_on_arrival_and_nothing_before(target):
    env = ReachX(gym.make("mtnerve/Walker-Hopper-v0"), target)
    env.reset(seed=0)
    start = env.unwrapped.torso_x()
    rng = np.random.default_rng(1)
    for _ in range(200):
        _, r, terminated, truncated, info = env.step(rng.uniform(-1, 1, 3))
        moved = env.unwrapped.torso_x() - start
        arrived = moved <= target if target < 0 else moved >= target
        assert r == float(arrived) and info["reached"] == arrived
        if arrived:
            assert terminated
        if terminated or truncated:
            break
    with pytest.raises(ValueError, match="target of 0 m"):
        ReachX(gym.make("mtnerve/Walker-Hopper-v0"), 0.0)


def test_a_choice_runs_its_skill_for_k_control_steps(diayn_run):
    env = make_control_env(diayn_run, "mtnerve/Walker-Hopper-v0", -4.0, k=5)
    obs, _ = env.reset(seed=3)
    after, *_ = env.step(2)
    # by hand: the same reset, five deterministic actions of skill 2
    by_hand = gym.make("mtnerve/Walker-Hopper-v0")
    o, _ = by_hand.reset(seed=3)
    x0 = by_hand.unwrapped.torso_x()
    for _ in range(5):
        o, _, terminated, truncated, _ = by_hand.step(env.policy.act(o, env.morphology, skill=2))
        if terminated or truncated:
            break
    np.testing.assert_array_equal(after[:-1], o)
    assert after[-1] == pytest.approx(by_hand.unwrapped.torso_x() - x0)
    assert env.action_space.n == 3 and obs.shape == (env.morphology.obs_dim + 1,)


def test_a_trained_controller_loads_back_and_its_success_rate_is_a_share(diayn_run, tmp_path):
    settings = ControllerSettings(decisions=64, envs=2, rollout=16, minibatch=16)
    rows = []
    net = train_controller(lambda: make_control_env(diayn_run, "mtnerve/Walker-Hopper-v0", -0.05, 10), settings,
                           rows.append)  # fmt: skip
    assert [r["decisions"] for r in rows] == [32, 64]
    save_controller(net, tmp_path, {"checkpoint": str(diayn_run), "env": "mtnerve/Walker-Hopper-v0",
                                    "target": -0.05, "k": 10})  # fmt: skip
    back, meta, env = load_controller(tmp_path)
    obs = torch.randn(4, env.observation_space.shape[0])
    with torch.no_grad():
        assert torch.equal(net(obs)[0].probs, back(obs)[0].probs)
    rate = success_rate(lambda o: int(back(torch.as_tensor(o).unsqueeze(0))[0].probs.argmax()), env, 3)
    assert 0.0 <= rate <= 1.0 and rate * 3 == round(rate * 3)
