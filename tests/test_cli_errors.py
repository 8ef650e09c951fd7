"""A bad setting ends ``mtnerve train`` with one ``mtnerve train: error: …`` line and exit 2, before any run
dir is written; mtnerve's warnings are one ``mtnerve train: warning: …`` line each."""

import importlib.util
from pathlib import Path

import pytest
import yaml
from helpers import small_model

from mtnerve import fast
from mtnerve.cli import main

TINY = {
    "model": small_model("nervenet"),
    "env": {"walkers": ["Hopper"], "envs_per_walker": 1},
    "ppo": {"steps_per_env": 16, "epochs": 1, "minibatch_size": 16},
    "train": {"total_steps": 16, "checkpoint_every": 1, "progress": False},
    "wandb": {"mode": "disabled"},
}


@pytest.fixture
def config(tmp_path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    return path


def train(config: Path, run: Path, *extra: str) -> int:
    return main(["train", "--config", str(config), "--run-dir", str(run), *extra])


def test_an_init_fresh_name_of_no_parameter_is_a_clean_error_and_leaves_no_run_dir(config, tmp_path, capsys):
    assert train(config, tmp_path / "source") == 0
    capsys.readouterr()
    assert train(config, tmp_path / "new", "--init-from", str(tmp_path / "source"), "train.init_fresh=[foo]") == 2
    err = capsys.readouterr().err
    assert "mtnerve train: error: train.init_fresh: foo names no parameter" in err and "Traceback" not in err
    assert not (tmp_path / "new").exists()


def test_an_unknown_kernels_mode_is_refused_before_the_run_dir_is_made(config, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(fast.build, "_mode", "bogus")
    assert train(config, tmp_path / "run") == 2
    assert "mtnerve train: error: MTNERVE_KERNELS must be one of" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    assert main(["eval", "--checkpoint", str(tmp_path / "run"), "--env", "mtnerve/Walker-Hopper-v0"]) == 2
    assert "mtnerve eval: error: MTNERVE_KERNELS" in capsys.readouterr().err


def test_a_setting_with_no_effect_is_one_warning_line_in_mtnerves_form(config, tmp_path, capsys):
    assert train(config, tmp_path / "run", "ppo.target_kl=0.02") == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "target_kl" in line]
    assert len(lines) == 1 and lines[0].startswith("mtnerve train: warning: ppo.target_kl has no effect")
    assert "UserWarning" not in err


def test_a_resume_with_other_bodies_names_the_key_that_changed(config, tmp_path, capsys):
    assert train(config, tmp_path / "run") == 0
    capsys.readouterr()
    assert main(["train", "--resume", str(tmp_path / "run"), "env.walkers=[Wolf]"]) == 2
    err = capsys.readouterr().err
    assert "env.walkers: checkpoint ['Hopper'] vs config ['Wolf']" in err


def test_an_unknown_body_is_answered_with_the_walkers_and_the_families(config, tmp_path, capsys):
    assert train(config, tmp_path / "run", "env.walkers=[Cat]") == 2
    err = capsys.readouterr().err
    assert "unknown body 'Cat'" in err and "Hopper" in err and "Centipede-<N>" in err and "Snake-<N>" in err


def test_transfer_xml_of_an_unsupported_size_is_a_usage_error(capsys):
    path = Path(__file__).parent.parent / "tools" / "transfer.py"
    spec = importlib.util.spec_from_file_location("tools_transfer_cli", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    with pytest.raises(SystemExit) as exit_info:
        tool.main(["xml", "Centipede-7"])
    assert exit_info.value.code == 2
    assert "error: Centipede-7: a Centipede has an even number of legs" in capsys.readouterr().err
