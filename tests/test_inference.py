"""load_policy: a checkpoint becomes a policy that acts exactly like the trained one, on any body it supports."""

from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from helpers import one_env_config, write_hostile_checkpoint

import mtnerve  # noqa: F401
from mtnerve.checkpoint import CheckpointError
from mtnerve.inference import LoadedPolicy, UnsupportedBodyError, load_policy
from mtnerve.morphology import Morphology
from mtnerve.train import train
from mtnerve.walkers import WALKER_SPECS

ASSETS = Path(gymnasium.__file__).parent / "envs/mujoco/assets"


def tiny_config(kind: str):
    """Two walkers, one env each, one 32-step iteration, wandb off."""
    return one_env_config(kind, walkers=("Hopper", "Wolf"), total_steps=64, seed=1)


@pytest.fixture(scope="module", params=["nervenet", "mlp"])
def trained(request, tmp_path_factory):
    run = tmp_path_factory.mktemp(f"run_{request.param}")
    return run, train(tiny_config(request.param), run)


def random_obs(m: Morphology, k: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(k, m.obs_dim)).astype(np.float32)


def test_loaded_policy_gives_same_actions_as_trained_policy_in_memory(trained):
    run, result = trained
    loaded = load_policy(run)
    for task, walker in enumerate(["Hopper", "Wolf"]):
        env_morph = Morphology.from_xml(WALKER_SPECS[walker].xml_path, name=walker)  # a new object, as an env has
        obs = random_obs(env_morph, 7)
        x = result.obs_normalizer.normalize(torch.from_numpy(obs), result.policy.morphologies[task])
        with torch.inference_mode():
            want = result.policy([x], [task], with_value=False).mean[0].clamp(-1, 1).numpy()
        got = loaded.act(obs, env_morph)
        assert got.shape == (7, env_morph.act_dim) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_act_takes_one_observation_or_a_batch_and_clips_to_the_action_range(trained):
    run, _ = trained
    loaded = load_policy(run)
    m = loaded.morphologies[0]
    obs = random_obs(m, 4) * 50
    batch = loaded.act(obs, m)
    single = loaded.act(obs[1], m)
    assert single.shape == (m.act_dim,)
    np.testing.assert_allclose(single, batch[1], atol=1e-6)
    tight = loaded.act(torch.from_numpy(obs), m, low=-0.01, high=0.01)
    assert np.all(np.abs(tight) <= 0.01 + 1e-7)
    with pytest.raises(ValueError, match="must be"):
        loaded.act(np.zeros(m.obs_dim + 1), m)


def test_stochastic_actions_are_reproducible_with_a_seeded_generator(trained):
    loaded = load_policy(trained[0])
    m = loaded.morphologies[0]
    obs = random_obs(m, 3)
    a = loaded.act(obs, m, deterministic=False, generator=torch.Generator().manual_seed(5))
    b = loaded.act(obs, m, deterministic=False, generator=torch.Generator().manual_seed(5))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, loaded.act(obs, m))


def test_loaded_policy_exposes_training_bodies_config_and_checkpoint(trained):
    run, result = trained
    loaded = load_policy(run)
    assert isinstance(loaded, LoadedPolicy)
    assert [m.name for m in loaded.morphologies] == ["Hopper", "Wolf"]
    assert loaded.config == tiny_config(loaded.model_kind)
    assert Path(loaded.path).parent == run / "checkpoints"
    assert loaded.global_step == result.global_step
    # the same body read from another file path is still the training body
    assert loaded.task_of(Morphology.from_xml(WALKER_SPECS["Wolf"].xml_path, name="somewhere-else")) == 1


def test_loading_a_checkpoint_does_not_repeat_the_runs_no_effect_warnings(trained):
    """A checkpoint saved before a config key existed holds an incomplete section, which reads as keys a
    person set, so rebuilding it as a config warns about each setting the run ignores; restoring its
    policy (eval, sweeps, transfer) stays quiet and gives the same config."""
    import warnings

    from mtnerve.checkpoint import load_checkpoint, restore_policy
    from mtnerve.config import config_from_dict

    run, _ = trained
    ckpt = load_checkpoint(next((run / "checkpoints").glob("*.pt")))
    del ckpt["config"]["ppo"]["value_warmup_iterations"]  # as a checkpoint from before that key
    with pytest.warns(UserWarning, match="has no effect"):
        config_from_dict(ckpt["config"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, cfg = restore_policy(ckpt)
    assert cfg == config_from_dict(ckpt["config"], warn_ignored=False)


def test_only_graph_models_drive_an_unseen_body(trained):
    loaded = load_policy(trained[0])
    foreign = Morphology.from_xml(ASSETS / "walker2d_v5.xml")
    if loaded.model_kind == "nervenet":
        assert loaded.supports(foreign)
        assert loaded.act(random_obs(foreign, 2), foreign).shape == (2, foreign.act_dim)
    else:
        assert not loaded.supports(foreign)
        with pytest.raises(UnsupportedBodyError, match="cannot drive body 'walker2d_v5'.*trained on"):
            loaded.act(random_obs(foreign, 2), foreign)
        assert isinstance(UnsupportedBodyError("x"), ValueError)


def test_act_clips_to_the_bodys_control_range_by_default(trained, tmp_path):
    """A body whose motors take controls in [0.5, 2] (not the walkers' [-1, 1]): ``act`` without
    bounds stays inside its env's action space, the same as passing the space's bounds."""
    loaded = load_policy(trained[0])
    if loaded.model_kind != "nervenet":
        pytest.skip("only graph models drive a body they were not trained on")
    text = Path(WALKER_SPECS["Hopper"].xml_path).read_text().replace('ctrlrange="-1 1"', 'ctrlrange="0.5 2"')
    (tmp_path / "hopper_ranged.xml").write_text(text)
    env = gymnasium.make("mtnerve/Walker-v0", xml_file=str(tmp_path / "hopper_ranged.xml"))
    m = env.unwrapped.morphology
    obs = random_obs(m, 16)
    got = loaded.act(obs, m)
    assert all(env.action_space.contains(a) for a in got)
    np.testing.assert_array_equal(got, loaded.act(obs, m, low=env.action_space.low, high=env.action_space.high))
    assert (m.action_low, m.action_high) == (pytest.approx([0.5] * 3), pytest.approx([2.0] * 3))


def test_checkpoint_holding_pickled_code_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    bad = tmp_path / "evil.pt"
    write_hostile_checkpoint(bad, marker)
    with pytest.raises(CheckpointError, match="refused"):
        load_policy(bad)
    assert not marker.exists()


def test_init_from_checkpoint_copies_shared_weights_to_a_model_of_other_bodies(trained):
    from mtnerve.inference import init_from_checkpoint
    from mtnerve.models import build_model
    from mtnerve.ppo.normalizer import ObsNormalizer

    run, _ = trained
    loaded = load_policy(run)
    if loaded.model_kind != "nervenet":
        pytest.skip("fine-tuning onto other bodies needs a graph model")
    other = [Morphology.from_xml(WALKER_SPECS["Ostrich"].xml_path, name="Ostrich")]
    fresh = build_model(loaded.config.model, other)
    norm = ObsNormalizer()
    report = init_from_checkpoint(fresh, run, norm)
    assert report.normalizer and report.loaded and all(k.startswith("value_mlps") for k in report.skipped)
    obs = random_obs(other[0], 3)
    with torch.inference_mode():
        want = loaded.act(obs, other[0])
        got = fresh([norm.normalize(torch.from_numpy(obs), other[0])], [other[0]], with_value=False).mean[0]
    np.testing.assert_allclose(got.clamp(-1, 1).numpy(), want, atol=1e-6)


def test_init_from_checkpoint_maps_per_task_weights_by_body_not_by_index(trained):
    """Wolf is task 1 of the checkpoint and task 0 of the new run: its per-task layers (NerveNet's
    value MLP, every layer of the plain MLP) must come from checkpoint task 1, so the new model
    computes exactly what the trained one computes for Wolf."""
    from mtnerve.inference import init_from_checkpoint
    from mtnerve.models import build_model
    from mtnerve.ppo.normalizer import ObsNormalizer

    run, _ = trained
    loaded = load_policy(run)
    wolf = Morphology.from_xml(WALKER_SPECS["Wolf"].xml_path, name="Wolf")
    fresh = build_model(loaded.config.model, [wolf])
    norm = ObsNormalizer()
    report = init_from_checkpoint(fresh, run, norm)
    assert report.skipped == [] and report.loaded
    x = norm.normalize(torch.from_numpy(random_obs(wolf, 5)), wolf)
    with torch.inference_mode():
        got, want = fresh([x], [0]), loaded.policy([x], [1])
    torch.testing.assert_close(got.mean[0], want.mean[0])
    torch.testing.assert_close(got.log_std[0], want.log_std[0])
    torch.testing.assert_close(got.value[0], want.value[0])


def test_init_from_checkpoint_keeps_the_named_parameters_fresh_and_refuses_a_name_it_lacks(trained):
    """``keep_fresh=("log_std",)``: the same body's model takes every weight but the log std, which stays
    at ``model.init_log_std`` (the means equal the trained model's, the noise a new model's); a name
    that matches no parameter is refused, naming it."""
    from mtnerve.inference import init_from_checkpoint
    from mtnerve.models import build_model
    from mtnerve.ppo.normalizer import ObsNormalizer

    run, _ = trained
    loaded = load_policy(run)
    wolf = Morphology.from_xml(WALKER_SPECS["Wolf"].xml_path, name="Wolf")
    fresh = build_model(loaded.config.model, [wolf])
    norm = ObsNormalizer()
    report = init_from_checkpoint(fresh, run, norm, keep_fresh=("log_std",))
    assert report.skipped and all(k.split(".")[0] == "log_std" for k in report.skipped)
    x = norm.normalize(torch.from_numpy(random_obs(wolf, 5)), wolf)
    with torch.inference_mode():
        got, want = fresh([x], [0]), loaded.policy([x], [1])
    torch.testing.assert_close(got.mean[0], want.mean[0])
    assert torch.all(got.log_std[0] == loaded.config.model.init_log_std)
    assert not torch.equal(got.log_std[0], want.log_std[0])
    with pytest.raises(ValueError, match="train.init_fresh: log_sigma names no parameter"):
        init_from_checkpoint(build_model(loaded.config.model, [wolf]), run, keep_fresh=("log_sigma",))


def test_init_from_that_would_copy_nothing_is_refused_and_leaves_no_run(trained, tmp_path):
    """An MLP has no weights shared across bodies: fine-tuning one on a body it never saw would train
    from scratch under a name that says otherwise, so it is refused before a run is written."""
    run, _ = trained
    if load_policy(run).model_kind == "nervenet":
        pytest.skip("a graph model always shares its propagation and output weights")
    cfg = one_env_config("mlp", walkers=("HalfHumanoid",), total_steps=64, seed=1)
    with pytest.raises(CheckpointError, match="--init-from would copy nothing"):
        train(cfg, tmp_path / "fine", init_from=run)
    assert not (tmp_path / "fine").exists()


@pytest.mark.parametrize("name", ["multitask-nervenet.pt", "multitask-mlp-sharing.pt"])
def test_the_shipped_policies_load_and_drive_every_walker(name):
    """The checkpoints in checkpoints/ load through the safe loader and act on each of the five walkers."""
    path = Path(__file__).resolve().parent.parent / "checkpoints" / name
    policy = load_policy(path)
    assert policy.global_step == 5_000_000 and sorted(m.name for m in policy.morphologies) == sorted(mtnerve.WALKERS)
    for walker in mtnerve.WALKERS:
        env = gymnasium.make(mtnerve.env_id(walker))
        obs, _ = env.reset(seed=0)
        action = policy.act(obs, env.unwrapped.morphology)
        assert action.shape == env.action_space.shape and env.action_space.contains(action)


def test_the_shipped_centipede6_nervenet_drives_its_own_body_and_longer_ones():
    """checkpoints/centipede6-nervenet.pt (docs/TRANSFER.md) loads through the safe loader, is the adopted
    2M-step Centipede-6 run (the joint-role embedding on), the same weights as its run's last checkpoint,
    and acts on Centipede-6 and on bodies it never saw."""
    repo = Path(__file__).resolve().parent.parent
    policy = load_policy(repo / "checkpoints" / "centipede6-nervenet.pt")
    assert policy.global_step == 2_000_000 and [m.name for m in policy.morphologies] == ["Centipede-6"]
    assert policy.config.model.role_embedding
    run = load_policy(repo / "results" / "transfer" / "c6-nervenet-roles")
    assert all(torch.equal(a, b) for a, b in zip(policy.policy.state_dict().values(), run.policy.state_dict().values()))
    for body in ("Centipede-6", "Centipede-8", "CpCentipede-10"):
        env = gymnasium.make(mtnerve.env_id(body))
        obs, _ = env.reset(seed=0)
        action = policy.act(obs, env.unwrapped.morphology)
        assert action.shape == env.action_space.shape and env.action_space.contains(action)
