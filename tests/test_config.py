"""Configs: every shipped file loads; bad values are refused before any work, naming the key."""

from pathlib import Path

import pytest
import yaml

from mtnerve.config import Config, ConfigError, config_from_dict, load_config, save_config
from mtnerve.walkers import WALKER_SPECS

CONFIGS = sorted((Path(__file__).resolve().parent.parent / "configs").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config) and cfg.env.num_tasks >= 1


def test_shipped_configs_cover_the_issue():
    names = {p.name for p in CONFIGS}
    for name in ("default.yaml", "nervenet_multitask.yaml", "mlp_sharing_multitask.yaml", "mlp_aggregation_multitask.yaml",
                 "treenet_multitask.yaml", "mlp_single.yaml", "nervenet_single.yaml"):  # fmt: skip
        assert name in names


def test_dotted_overrides_set_nested_values():
    cfg = config_from_dict({}, ["ppo.lr=1e-4", "env.walkers=[Hopper]", "model.kind=mlp", "train.total_steps=2048"])
    assert cfg.ppo.lr == pytest.approx(1e-4)
    assert cfg.env.walkers == ["Hopper"]
    assert cfg.model.kind == "mlp"
    assert cfg.train.total_steps == 2048


@pytest.mark.parametrize(
    "data, overrides, key",
    [
        ({"ppo": {"learning_rate": 1e-3}}, [], "ppo.learning_rate"),  # unknown key
        ({"bogus": {}}, [], "bogus"),  # unknown section
        ({"ppo": {"lr": "fast"}}, [], "ppo.lr"),  # wrong type
        ({"ppo": {"epochs": 2.5}}, [], "ppo.epochs"),
        ({"ppo": {"norm_obs": 1}}, [], "ppo.norm_obs"),
        ({"train": {"total_steps": -5}}, [], "train.total_steps"),  # negative step count
        ({"ppo": {"value_warmup_iterations": -1}}, [], "ppo.value_warmup_iterations"),  # negative iteration count
        ({"ppo": {"steps_per_env": 0}}, [], "ppo.steps_per_env"),
        ({"env": {"walkers": ["Hopper", "Centaur"]}}, [], "env.walkers[1]"),  # unknown walker
        ({"env": {"xml_files": ["/no/such/file.xml"]}}, [], "env.xml_files[0]"),
        ({"model": {"kind": "perceiver"}}, [], "model.kind"),
        ({"model": {"hidden": "big"}}, [], "model.hidden"),
        ({}, ["model.hidden=0"], "model.hidden"),
        ({}, ["model.propagation_steps=-1"], "model.propagation_steps"),
        ({}, ["model.update=lstm"], "model.update"),
        ({}, ["model.aggregation=median"], "model.aggregation"),
        ({}, ["model.mlp_layers=[64, 0]"], "model.mlp_layers[1]"),
        ({}, ["ppo.gamma=1.5"], "ppo.gamma"),
        ({}, ["ppo.lr_schedule=cosine"], "ppo.lr_schedule"),
        ({}, ["ppo.nope=1"], "ppo.nope"),
        ({}, ["wandb.mode=sometimes"], "wandb.mode"),
        ({}, ["train.precision=float16"], "train.precision"),
        ({}, ["train.rollout_threads=0"], "train.rollout_threads"),
        ({"env": {"env_kwargs": {"ctrl_cost": 0.1, "bogus": 1}}}, [], "env.env_kwargs.bogus"),  # unknown env option
    ],
)
def test_bad_config_values_are_refused_naming_the_key(data, overrides, key):
    with pytest.raises(ConfigError) as err:
        config_from_dict(data, overrides)
    assert str(err.value).startswith(key + ":"), str(err.value)


@pytest.mark.parametrize("stems", [("robot", "robot"), ("Hopper",)])
def test_bodies_that_would_share_a_name_are_refused(tmp_path, stems):
    """A body's name is its walker or its MJCF file's stem, and metrics are keyed by it
    (``return/<name>``): two files with one stem, or a file named like a walker, would merge."""
    xml = (Path(__file__).parents[1] / "morphologies" / "Walker-Hopper.xml").read_text()
    files = []
    for i, stem in enumerate(stems):
        path = tmp_path / f"d{i}" / f"{stem}.xml"
        path.parent.mkdir()
        path.write_text(xml)
        files.append(str(path))
    data = {"env": {"walkers": ["Hopper", "Wolf"], "xml_files": files}}
    with pytest.raises(ConfigError, match=rf"^env\.xml_files\[{len(files) - 1}\]: .*named '{stems[-1]}'"):
        config_from_dict(data)
    data["env"]["xml_files"] = files[:-1] + [str(Path(files[-1]).with_name("other.xml"))]
    Path(data["env"]["xml_files"][-1]).write_text(xml)
    assert config_from_dict(data).env.num_tasks == 2 + len(files)  # renamed: accepted


def test_numbers_with_an_exponent_in_a_config_file_are_numbers(tmp_path):
    """PyYAML (YAML 1.1) reads ``1e-3`` as a string; a config file means the number."""
    path = tmp_path / "exp.yaml"
    path.write_text("ppo:\n  lr: 1e-3\n  clip_coef: 2E-1\ntrain:\n  total_steps: 2e5\n")
    cfg = load_config(path)
    assert (cfg.ppo.lr, cfg.ppo.clip_coef, cfg.train.total_steps) == (1e-3, 0.2, 200000)
    assert load_config(path, ["ppo.lr=5e-4"]).ppo.lr == 5e-4


def test_a_key_given_twice_in_a_config_file_is_refused(tmp_path):
    path = tmp_path / "twice.yaml"
    path.write_text("ppo:\n  lr: 1.0e-3\n  epochs: 4\n  lr: 2.0\n")
    with pytest.raises(ConfigError, match=r"(?s)twice\.yaml: not valid YAML: .*found the key 'lr' twice.*line 4"):
        load_config(path)


def test_load_config_names_the_file_and_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"train": {"total_steps": -1}}))
    with pytest.raises(ConfigError, match=r"train\.total_steps.*bad\.yaml"):
        load_config(path)


def test_saved_config_loads_back_equal(tmp_path):
    cfg = config_from_dict({}, ["ppo.lr=1e-4", "env.walkers=[Hopper, Wolf]", "model.output_layers=[32, 32]"])
    save_config(cfg, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == cfg


def test_mjcf_paths_are_stored_absolute_so_a_run_works_from_any_directory(tmp_path, monkeypatch):
    body = tmp_path / "bodies" / "hopper_copy.xml"
    body.parent.mkdir()
    body.write_text(Path(WALKER_SPECS["Hopper"].xml_path).read_text())
    monkeypatch.chdir(tmp_path)
    cfg = config_from_dict({"env": {"walkers": [], "xml_files": ["bodies/hopper_copy.xml"]}})
    assert cfg.env.xml_files == [str(body)]
    monkeypatch.chdir("/")
    assert config_from_dict(cfg.to_dict()) == cfg  # the saved config reads back from elsewhere


def test_options_the_model_does_not_read_warn_and_shipped_configs_do_not():
    """``model.hidden`` of an MLP, TreeNet's step count, a value readout under value="mlp": accepted
    (old configs keep working) but said to do nothing, since the run trains the same model without them."""
    import warnings

    with pytest.warns(UserWarning, match=r"model.body_nodes, model.hidden have no effect with model.kind='mlp'"):
        config_from_dict({"model": {"kind": "mlp", "hidden": 32, "body_nodes": True}})
    with pytest.warns(
        UserWarning, match=r"model.value_readout has no effect with model.kind='nervenet', model.value='mlp'"
    ):
        config_from_dict({"model": {"value_readout": "pool"}})
    with pytest.warns(UserWarning, match=r"model.propagation_steps has no effect with model.kind='treenet'"):
        config_from_dict({"model": {"kind": "treenet", "propagation_steps": 3}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        config_from_dict({"model": {"value": "gnn", "value_readout": "pool", "hidden": 32}})
        for path in sorted(Path(__file__).resolve().parent.parent.glob("configs/*.yaml")):
            load_config(path)


@pytest.mark.parametrize(
    "data, overrides, match",
    [
        (
            {"ppo": {"target_kl": 0.01}},
            [],
            r"ppo.target_kl has no effect with ppo.lr_schedule='linear' and ppo.kl_early_stop=false",
        ),
        (
            {},
            ["ppo.lr_schedule=constant", "ppo.lr_max=0.1"],
            r"ppo.lr_max has no effect with ppo.lr_schedule='constant'",
        ),
        ({"ppo": {"norm_obs": False, "obs_clip": 5.0}}, [], r"ppo.obs_clip has no effect with ppo.norm_obs=false"),
        (
            {"ppo": {"norm_reward": False, "reward_clip": 5.0}},
            [],
            r"ppo.reward_clip has no effect with ppo.norm_reward=false",
        ),
        (
            {"env": {"walkers": ["Hopper"]}, "ppo": {"task_weighting": "sample"}},
            [],
            r"ppo.task_weighting has no effect with one body",
        ),
        (
            {"model": {"kind": "mlp"}},
            ["train.precision=bfloat16"],
            r"train.precision has no effect with model.kind='mlp'",
        ),
        (
            {"model": {"aggregation": "max"}},
            ["train.precision=bfloat16"],
            r"train.precision has no effect with model.kind='nervenet' and this propagation variant",
        ),
    ],
)
def test_ppo_and_train_options_the_settings_do_not_read_warn(data, overrides, match):
    """A PPO or train option that the chosen settings never read is accepted, like a model option, with a
    warning that the run trains the same without it; the warning fires when the option is written in the
    config, even at its default value (every multi-task config once set target_kl: 0.01 under a linear lr)."""
    with pytest.warns(UserWarning, match=match):
        config_from_dict(data, overrides)


def test_ppo_options_that_the_settings_read_do_not_warn():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        config_from_dict({"ppo": {"target_kl": 0.02, "lr_schedule": "kl_adaptive", "lr_min": 1e-6, "lr_max": 0.1}})
        config_from_dict({"ppo": {"target_kl": 0.02, "kl_early_stop": True}})
        config_from_dict({"ppo": {"task_weighting": "sample"}})  # five bodies: the weighting matters
        config_from_dict({}, ["train.precision=bfloat16"])  # the default NerveNet: its propagation runs in bf16


def test_a_resolved_config_warns_only_for_values_away_from_their_defaults(tmp_path):
    """A run's config.yaml lists every key; reading it back (resume, eval) must not warn about the keys that
    nobody wrote, such as target_kl at its default under a linear lr, but still warns about a changed one."""
    import warnings

    save_config(config_from_dict({}), tmp_path / "plain.yaml")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_config(tmp_path / "plain.yaml")
    with pytest.warns(UserWarning, match="ppo.target_kl has no effect"):
        changed = config_from_dict({"ppo": {"target_kl": 0.05}})
    save_config(changed, tmp_path / "changed.yaml")
    with pytest.warns(UserWarning, match="ppo.target_kl has no effect"):
        load_config(tmp_path / "changed.yaml")
