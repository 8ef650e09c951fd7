"""Runs and results hold no path of the machine that made them, and load from a clone anywhere."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
import yaml
from helpers import small_model

from mtnerve.assets import locate_xml, portable_path, resolve_asset, search_dirs
from mtnerve.checkpoint import load_checkpoint
from mtnerve.cli import main
from mtnerve.config import ConfigError, config_from_dict
from mtnerve.inference import load_policy
from mtnerve.train import train

REPO = Path(__file__).resolve().parent.parent
HOPPER = Path(resolve_asset("gymnasium:hopper.xml"))


def foreign_run_config(xml: str):
    return config_from_dict({
        "model": small_model("nervenet"),
        "env": {"walkers": ["Hopper"], "xml_files": [xml], "envs_per_walker": 1},
        "ppo": {"steps_per_env": 32, "epochs": 1, "minibatch_size": 32},
        "train": {"total_steps": 64, "checkpoint_every": 1, "progress": False, "seed": 0},
        "wandb": {"mode": "disabled"},
    })  # fmt: skip


def test_portable_path_names_gymnasium_assets_and_files_under_the_base_and_leaves_others_absolute(tmp_path):
    assert portable_path(HOPPER) == "gymnasium:hopper.xml"
    # An old venv's asset, no longer there, still reads as gymnasium's.
    assert portable_path("/gone/.venv/lib/python3.11/site-packages/gymnasium/envs/mujoco/assets/ant.xml") == (
        "gymnasium:ant.xml"
    )
    assert portable_path(tmp_path / "bodies" / "a.xml", base=tmp_path) == "bodies/a.xml"
    assert portable_path("/elsewhere/a.xml", base=tmp_path) == "/elsewhere/a.xml"


def test_locate_xml_finds_a_relative_file_near_the_run_and_an_old_absolute_path_in_this_checkout(tmp_path):
    (tmp_path / "clone" / "bodies").mkdir(parents=True)
    body = tmp_path / "clone" / "bodies" / "robot.xml"
    shutil.copy(HOPPER, body)
    run = tmp_path / "clone" / "results" / "run"
    run.mkdir(parents=True)
    dirs = search_dirs(run)
    assert locate_xml("bodies/robot.xml", dirs) == body
    assert locate_xml("/old/checkout/bodies/robot.xml", dirs) == body
    assert locate_xml("bodies/nothing.xml", dirs) is None
    assert locate_xml("gymnasium:hopper.xml", dirs) == HOPPER


def test_a_run_dir_copied_elsewhere_with_its_foreign_body_evaluates_there(tmp_path, monkeypatch, capsys):
    first = tmp_path / "first"
    first.mkdir()
    shutil.copy(HOPPER, first / "robot.xml")
    monkeypatch.chdir(first)
    train(foreign_run_config("robot.xml"), Path("runs/r"))
    saved = yaml.safe_load(Path("runs/r/config.yaml").read_text())
    assert saved["env"]["xml_files"] == ["robot.xml"]  # as written, not this machine's absolute path
    ckpt = load_checkpoint("runs/r")
    assert ckpt["config"]["env"]["xml_files"] == ["robot.xml"]
    assert [b["source"] for b in ckpt["bodies"]] == ["mtnerve:Hopper", "robot.xml"]

    moved = tmp_path / "moved"
    shutil.copytree(first, moved)
    shutil.rmtree(first)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    capsys.readouterr()
    code = main(["eval", "--checkpoint", str(moved / "runs" / "r"), "--env", "mtnerve/Walker-Hopper-v0",
                 "--episodes", "1", "--max-steps", "20", "--json"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert len(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["returns"]) == 1


def test_a_training_body_found_nowhere_is_named_with_how_to_pass_it_and_eval_xml_stands_in(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    shutil.copy(HOPPER, tmp_path / "robot.xml")
    train(foreign_run_config("robot.xml"), Path("run"))
    (tmp_path / "robot.xml").rename(tmp_path / "kept.xml")
    with pytest.raises(ConfigError, match=r"env.xml_files\[0\]: no such MJCF file 'robot.xml'.*--xml"):
        load_policy("run")
    code = main(["eval", "--checkpoint", "run", "--env", "mtnerve/Walker-Hopper-v0", "--episodes", "1",
                 "--max-steps", "5"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "a file named 'robot.xml' with --xml" in err
    stand_in = tmp_path / "other" / "robot.xml"
    stand_in.parent.mkdir()
    (tmp_path / "kept.xml").rename(stand_in)
    assert main(["eval", "--checkpoint", "run", "--xml", str(stand_in), "--episodes", "1", "--max-steps", "5"]) == 0


# ---------------------------------------------------------------------- the committed results
ABSOLUTE = re.compile(r"(?<![\w.:/~-])/(?:home|root|work|tmp|Users|mnt|opt|data|var)/[\w.-]+")


def _committed(*dirs: str) -> list[Path]:
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", *dirs], cwd=REPO, capture_output=True, text=True, check=True).stdout
    # A run still training here replaces its committed checkpoint: what is gone from the tree is skipped.
    return [REPO / line for line in out.splitlines() if line and (REPO / line).is_file()]


def _strings(obj):
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _strings(k)
            yield from _strings(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _strings(v)


def test_no_committed_result_or_checkpoint_holds_an_absolute_path():
    found = []
    for path in _committed("results", "checkpoints"):
        if path.suffix == ".pt":
            state = torch.load(path, map_location="cpu", weights_only=True)
            meta = {k: v for k, v in state.items() if k in ("config", "bodies", "transfer")}
            found += [f"{path.relative_to(REPO)}: {s}" for s in _strings(meta) if os.path.isabs(s)]
        elif path.suffix in (".png", ".gif", ".mp4"):
            continue
        else:
            text = path.read_text(errors="replace")
            found += [f"{path.relative_to(REPO)}: {m.group(0)}" for m in ABSOLUTE.finditer(text)]
    assert not found, "\n".join(found[:20])


def test_the_shipped_checkpoints_and_the_ant_example_load_from_copies_at_another_path(tmp_path, monkeypatch):
    shutil.copytree(REPO / "checkpoints", tmp_path / "checkpoints")
    shutil.copytree(REPO / "results" / "examples" / "ant-nervenet", tmp_path / "ant-nervenet")
    monkeypatch.chdir(tmp_path)
    for path in sorted((tmp_path / "checkpoints").glob("*.pt")):
        assert load_policy(path).morphologies
    assert main(["eval", "--checkpoint", "ant-nervenet", "--xml", resolve_asset("gymnasium:ant.xml"),
                 "--episodes", "1", "--max-steps", "20"]) == 0  # fmt: skip
