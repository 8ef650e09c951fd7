"""DIAYN (``algo: diayn``): the pseudo-reward, skills held for an episode, the discriminator's prior, a
skill-conditioned checkpoint through the CLI, and an exact resume after SIGKILL."""

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import start_and_kill

from mtnerve.checkpoint import load_checkpoint
from mtnerve.cli import main
from mtnerve.config import ConfigError, config_from_dict
from mtnerve.diayn import prior_columns, pseudo_reward
from mtnerve.envs.group import reset_tasks
from mtnerve.inference import load_policy
from mtnerve.train import train
from mtnerve.train_sac import build_sac_run, env_step

K = 4
TOTAL = 600  # one body, two envs: 300 control steps, 6 rows of 50


def diayn_config(*overrides: str):
    return config_from_dict({
        "algo": "diayn",
        "model": {"kind": "mlp"},
        "env": {"walkers": ["Hopper"], "envs_per_walker": 2},
        "sac": {"learning_starts": 100, "batch_size": 32, "hidden": [16, 16], "steps_per_iteration": 50,
                "buffer_size": 5000},
        "diayn": {"skills": K, "hidden": [16, 16], "prior": "xvel_height"},
        "train": {"total_steps": TOTAL, "checkpoint_every": 1, "keep_checkpoints": 1, "progress": False, "seed": 4},
        "wandb": {"mode": "disabled"},
    }, list(overrides))  # fmt: skip


def rows(run):
    out = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if not k.startswith("time/") and k != "sps"} for r in out]


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    run = tmp_path_factory.mktemp("diayn") / "whole"
    train(diayn_config(), run)
    return run


def test_the_pseudo_reward_is_log_q_of_the_skill_minus_log_of_its_prior():
    logits = torch.tensor([[2.0, 0.0, -1.0, 0.5], [0.0, 0.0, 0.0, 0.0]])
    z = torch.tensor([0, 3])
    first = 2.0 - math.log(math.exp(2.0) + 1.0 + math.exp(-1.0) + math.exp(0.5))
    expected = [first + math.log(4), math.log(0.25) + math.log(4)]  # the second at chance: 0
    assert pseudo_reward(logits, z).tolist() == pytest.approx(expected)


def test_a_skill_is_held_through_its_episode_and_drawn_anew_when_it_ends(tmp_path):
    run = build_sac_run(diayn_config(), tmp_path)
    reset_tasks(run.tasks, 0, 0)
    for _ in range(300):  # random actions: the Hopper falls every few dozen steps
        env_step(run, learning=False)
    b = run.buffers[0]
    skill = b.skill[: len(b), 0].reshape(-1, 2)  # rows: control step t, env j
    ended = b.terminated[: len(b)].reshape(-1, 2)
    one_hot = b.obs[: len(b), -K:].reshape(-1, 2, K).argmax(-1)
    assert (one_hot == skill).all()  # what the actor saw is the stored skill
    for j in range(2):
        assert ended[:, j].sum() >= 3
        same = skill[1:, j] == skill[:-1, j]
        assert same[ended[:-1, j] == 0].all()  # no change inside an episode
    redrawn = np.concatenate([skill[1:, j][ended[:-1, j] == 1] != skill[:-1, j][ended[:-1, j] == 1] for j in range(2)])
    assert redrawn.any()  # a new draw after an end (the same skill again has chance 1/K)


def test_the_xvel_height_prior_reads_the_torsos_forward_velocity_and_height():
    env = gym.make("mtnerve/Walker-Hopper-v0")
    obs, _ = env.reset(seed=0)
    cols = prior_columns(env.unwrapped.morphology, "xvel_height")
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    data = env.unwrapped.data  # Hopper's root joints: rootx (slide), rootz (slide), rooty (hinge)
    np.testing.assert_allclose(obs[cols], [data.qvel[0], data.qpos[1]], rtol=1e-6, atol=1e-7)
    assert prior_columns(env.unwrapped.morphology, "obs") is None


def test_a_diayn_run_logs_its_skills_and_every_skill_of_its_checkpoint_runs_through_the_cli(whole, capsys):
    last = rows(whole)[-1]
    assert {"log_q/Hopper", "disc_accuracy/Hopper", "entropy/Hopper", "skill_distance_max/Hopper"} <= set(last)
    assert last["alpha/Hopper"] == pytest.approx(0.1)  # the fixed temperature
    assert load_policy(whole).skills == K
    for z in range(K):
        assert main(["eval", "--checkpoint", str(whole), "--env", "mtnerve/Walker-Hopper-v0", "--skill", str(z),
                     "--episodes", "1", "--max-steps", "20"]) == 0  # fmt: skip
        assert f"skill {z} of {K}" in capsys.readouterr().out
    assert main(["eval", "--checkpoint", str(whole), "--env", "mtnerve/Walker-Hopper-v0"]) == 2
    assert "choose one with --skill Z" in capsys.readouterr().err
    policy = load_policy(whole)
    obs = np.zeros(policy.morphologies[0].obs_dim, np.float32)
    a0, a1 = policy.act(obs, policy.morphologies[0], skill=0), policy.act(obs, policy.morphologies[0], skill=1)
    assert a0.shape == (3,) and not np.allclose(a0, a1)


def test_a_sigkilled_diayn_run_resumed_computes_what_the_uninterrupted_run_computes(whole, tmp_path):
    run = start_and_kill(diayn_config(), tmp_path)
    assert load_checkpoint(run)["global_step"] < TOTAL, "the run finished before it could be killed"
    train(diayn_config(), run, resume=True)
    assert rows(run) == rows(whole)
    a, b = load_checkpoint(run), load_checkpoint(whole)
    assert all(torch.equal(a["policy"][k], b["policy"][k]) for k in b["policy"])
    disc_a, disc_b = a["skills"]["discriminators"], b["skills"]["discriminators"]
    assert all(torch.equal(disc_a[k], disc_b[k]) for k in disc_b)


def test_diayn_takes_the_sac_section_and_its_own_and_refuses_ppos():
    with pytest.raises(ConfigError, match=r"ppo\.lr: a setting of algo: ppo, and this config trains algo: diayn"):
        config_from_dict({"algo": "diayn", "model": {"kind": "mlp"}, "ppo": {"lr": 1e-3}})
    with pytest.raises(ConfigError, match=r"diayn\.skills: a setting of algo: diayn, and this config trains algo: sac"):
        config_from_dict({"algo": "sac", "model": {"kind": "mlp"}, "diayn": {"skills": 5}})
    with pytest.raises(ConfigError, match=r"diayn\.prior: must be one of"):
        diayn_config("diayn.prior=xz")
    with pytest.raises(ConfigError, match="diayn.prior: prior 'xy' needs a free-floating root"):
        train(diayn_config("diayn.prior=xy"), Path("/nonexistent/never-made"))
    d = diayn_config().to_dict()
    assert d["algo"] == "diayn" and "sac" in d and d["diayn"]["skills"] == K and "ppo" not in d


def test_the_skills_report_counts_the_discriminators_hits_as_a_hand_count_does(whole, tmp_path, capsys):
    from mtnerve.skills import discriminator_of, headline, report

    rows = report(whole, "mtnerve/Walker-Hopper-v0", tmp_path / "report", episodes=2, max_steps=25, pictures=False)
    assert [r["skill"] for r in rows] == list(range(K))
    # by hand: the same deterministic episodes, stepped here, and the discriminator's argmax counted
    policy = load_policy(whole)
    disc, columns = discriminator_of(load_checkpoint(whole), 0, policy)
    env = gym.make("mtnerve/Walker-Hopper-v0", disable_env_checker=True)
    morph = env.unwrapped.morphology
    for z, row in enumerate(rows):
        hits = steps = episode_hits = 0
        for e in range(2):
            obs, _ = env.reset(seed=e)
            seen = []
            for _ in range(25):
                obs, _, terminated, truncated, _ = env.step(policy.act(obs, morph, skill=z))
                seen.append(obs[columns])
                if terminated or truncated:
                    break
            with torch.no_grad():
                logits = disc(torch.tensor(np.stack(seen), dtype=torch.float32))
            hits += int((logits.argmax(1) == z).sum())
            steps += len(seen)
            episode_hits += int(torch.log_softmax(logits, 1).sum(0).argmax() == z)
        assert row["step_accuracy"] == pytest.approx(hits / steps)
        assert row["episode_accuracy"] == pytest.approx(episode_hits / 2)
    assert (tmp_path / "report" / "skills.csv").read_text().splitlines()[0].startswith("skill,episodes,distance")
    accuracy = sum(r["episode_accuracy"] for r in rows) / K
    assert headline(rows).startswith(f"skill_accuracy={accuracy:.3f} distance_range=")


def test_the_skills_command_writes_its_pictures_and_ends_with_its_headline(whole, tmp_path, capsys):
    out = tmp_path / "skills"
    assert main(["skills", "--checkpoint", str(whole), "--env", "mtnerve/Walker-Hopper-v0", "--episodes", "1",
                 "--max-steps", "8", "--out", str(out)]) == 0  # fmt: skip
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("skill_accuracy=")
    assert {p.name for p in out.iterdir()} == {"skills.csv", "torso_x.png", "skills.png"}
    assert main(["skills", "--checkpoint", str(whole), "--env", "mtnerve/Walker-Wolf-v0", "--out", str(out)]) == 2
    assert "mtnerve skills: error: model kind 'mlp' cannot drive body 'Wolf'" in capsys.readouterr().err


def test_the_xy_prior_reads_a_free_roots_x_and_y_from_qpos_at_the_last_state_before_a_reset():
    """Batched (one MuJoCo batch, the state read in bulk) and one env at a time (each env's qpos before
    its reset) give the same x-y after every step, resets included; where no episode ended it is the
    simulator's qpos[0:2] (the free joint's position)."""
    from mtnerve.envs.group import TaskEnvs, make_env_fn

    cfg = config_from_dict({"env": {"walkers": ["Centipede-4"], "envs_per_walker": 3}})
    both = [TaskEnvs([make_env_fn(cfg.env, 0)] * 3, batched=b) for b in (True, False)]
    for t in both:
        t.reset(seed=5)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(150):
        a = rng.uniform(-1, 1, (3, both[0].morphology.act_dim))
        out = [t.step(a, 0) for t in both]
        np.testing.assert_array_equal(both[0].root_xy, both[1].root_xy)
        ended = set(out[0][4])
        ends += len(ended)
        for j in set(range(3)) - ended:
            np.testing.assert_array_equal(both[0].root_xy[j], both[0].batch.qpos[j, :2])
    assert ends > 0  # some episodes ended (and reset) on the way
    assert prior_columns(both[0].morphology, "xy") == "xy"
    with pytest.raises(ValueError, match="prior 'xy' needs a free-floating root"):
        prior_columns(load_policy_morphology_hopper(), "xy")


def load_policy_morphology_hopper():
    return gym.make("mtnerve/Walker-Hopper-v0").unwrapped.morphology


def test_a_conditioned_graph_model_gives_the_code_to_every_joint_from_the_first_step():
    """NerveNet's ``conditions``: the code is added to every node's initial state, so with one propagation
    step every joint's action moves with it (root-only conditioning would reach only the root's children)."""
    from mtnerve.models import ModelConfig, build_model

    wolf = gym.make("mtnerve/Walker-Wolf-v0").unwrapped.morphology
    torch.manual_seed(0)
    net = build_model(ModelConfig(hidden=16, propagation_steps=1, output_layers=[16]), [wolf], conditions=3)
    with torch.no_grad():
        for p in net.action_head.parameters():  # away from the tiny output init, so every joint reads its state
            p.normal_()
    obs = torch.randn(2, wolf.obs_dim)
    codes = [torch.eye(3)[[0, 0]], torch.eye(3)[[1, 1]]]
    with torch.no_grad():
        a, b = (net([obs], [0], with_value=False, condition=[c]).mean[0] for c in codes)
    assert (a - b).abs().min() > 0  # every joint of every sample
    with pytest.raises(ValueError, match="takes a condition with every sample"):
        net([obs], [0], with_value=False)


def test_one_skill_conditioned_graph_policy_over_two_bodies_runs_each_skill_on_a_body_it_never_saw(tmp_path, capsys):
    cfg = diayn_config("env.walkers=[Hopper,Wolf]", "env.envs_per_walker=1", "model.kind=nervenet",
                       "model.log_std=state", "model.hidden=16", "model.propagation_steps=2")  # fmt: skip
    run = tmp_path / "graph"
    train(cfg, run)
    last = rows(run)[-1]
    assert {"disc_accuracy/Hopper", "disc_accuracy/Wolf"} <= set(last)
    policy = load_policy(run)
    assert policy.skills == K and policy.supports_unseen_bodies
    horse = gym.make("mtnerve/Walker-Horse-v0").unwrapped.morphology
    obs = np.random.default_rng(0).normal(size=horse.obs_dim).astype(np.float32)
    actions = [policy.act(obs, horse, skill=z) for z in range(K)]
    assert all(not np.allclose(actions[0], a) for a in actions[1:])
    assert main(["eval", "--checkpoint", str(run), "--env", "mtnerve/Walker-Horse-v0", "--skill", "2",
                 "--episodes", "1", "--max-steps", "20"]) == 0  # fmt: skip
    assert "skill 2 of 4" in capsys.readouterr().out


def test_a_skill_fine_tuned_on_the_walkers_reward_starts_from_the_diayn_run_and_keeps_its_skill(whole, tmp_path):
    """``diayn.finetune_skill`` with ``--init-from``: the run starts from the DIAYN run's actor and critics,
    every episode takes the one skill, the reward is the env's (no discriminator figures) and the
    policy acts from the first step."""
    from mtnerve.sac.buffer import ReplayBuffer

    run = tmp_path / "ft"
    cfg = diayn_config("diayn.finetune_skill=2", "train.total_steps=200", "sac.learning_starts=100000")
    train(cfg, run, init_from=whole)  # no update yet (learning_starts): the weights are the source's
    source, tuned = load_checkpoint(whole), load_checkpoint(run)
    assert all(torch.equal(source["policy"][k], tuned["policy"][k]) for k in source["policy"])
    assert all(torch.equal(source["learner"]["critics"][k], v) for k, v in tuned["learner"]["critics"].items())
    assert tuned["warm"] is True
    buffer = ReplayBuffer(5000, 11 + K, 3, {"skill": 1, "next_feat": 2})
    buffer.load(next((run / "replay").glob("Hopper-*.npz")))
    assert (buffer.skill[: len(buffer)] == 2).all() and len(buffer) == 200
    assert (buffer.obs[: len(buffer), -K:].argmax(1) == 2).all()
    # with updates: SAC learns from the env's reward, and the discriminators rest
    learning = tmp_path / "ft-learning"
    train(diayn_config("diayn.finetune_skill=2", "train.total_steps=300", "sac.learning_starts=50"), learning,
          init_from=whole)  # fmt: skip
    last = rows(learning)[-1]
    assert last["updates"] > 0 and not any(k.startswith(("log_q/", "disc_accuracy/")) for k in last)
    disc = load_checkpoint(learning)["skills"]["discriminators"]
    assert all(torch.equal(source["skills"]["discriminators"][k], v) for k, v in disc.items())
    with pytest.raises(Exception, match=r"--init-from needs the same actor, critics and bodies \(.*diayn.skills"):
        train(diayn_config("diayn.skills=5", "diayn.finetune_skill=2"), tmp_path / "bad", init_from=whole)
    assert not (tmp_path / "bad").exists()


def test_sac_temperature_settings_warn_that_diayn_does_not_read_them():
    with pytest.warns(UserWarning, match=r"sac.alpha has no effect with algo: diayn"):
        config_from_dict({"algo": "diayn", "model": {"kind": "mlp"}, "sac": {"alpha": 0.2}})
