"""A non-editable wheel, installed into a fresh virtual environment and run from outside the repository,
has everything a user needs: the walkers' MJCF files, the C++ backend's source, every module.

The fresh venv gets no site packages of the system and none of the repository. Its third-party packages
(torch, mujoco, gymnasium, ...) are those of the venv running the tests, offered through a ``.pth`` file
that names a folder of links to each of them, leaving out mtnerve's own entries (the editable install's
finder and metadata), so that nothing can import mtnerve from the checkout. Installing torch afresh
would cost minutes and test nothing of ours.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
SHIPPED = ("pyproject.toml", "setup.py", "README.md", "mtnerve", "morphologies")

pytestmark = pytest.mark.slow


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def _source_files() -> set[str]:
    """What the wheel must hold: every file of the package and the walkers' MJCF files, as installed."""
    files = {
        str(p.relative_to(REPO))
        for p in (REPO / "mtnerve").rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    }
    files |= {f"mtnerve/morphologies/{p.name}" for p in (REPO / "morphologies").glob("*.xml")}
    return files


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(the fresh venv's python, the built wheel)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy: building in place would leave build/ and *.egg-info in the checkout
    src.mkdir()
    for name in SHIPPED:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(path, src / name)
    pip = [sys.executable, "-m", "pip"]
    _run([*pip, "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"), str(src)], tmp)
    (wheel,) = (tmp / "dist").glob("mtnerve-*.whl")

    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp)
    python = venv / "bin" / "python"
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp).strip())
    deps = tmp / "deps"
    deps.mkdir()
    for entry in Path(sysconfig.get_path("purelib")).iterdir():
        name = entry.name.lower()
        if name.startswith(("mtnerve", "__editable__")) or "mtnerve" in name or entry.suffix == ".pth":
            continue
        (deps / entry.name).symlink_to(entry)
    (site / "third_party.pth").write_text(f"{deps}\n")
    _run([*pip, "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)], tmp)
    return python, wheel


def test_the_wheel_holds_every_module_the_walkers_and_the_backend_source(installed):
    _, wheel = installed
    with zipfile.ZipFile(wheel) as zf:
        names = {n for n in zf.namelist() if not n.startswith("mtnerve-")}
    missing = _source_files() - names
    assert not missing, f"not in the wheel: {sorted(missing)}"


def test_an_installed_wheel_makes_every_walker_and_trains_outside_the_repository(installed, tmp_path):
    python, _ = installed
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(WANDB_MODE="disabled", MUJOCO_GL="egl", MTNERVE_KERNELS="torch")  # torch ops: no 30-60 s build
    check = (
        "import gymnasium as gym, mtnerve, mtnerve.walkers as w\n"
        f"assert not mtnerve.__file__.startswith({str(REPO)!r}), mtnerve.__file__\n"
        "assert w.MORPHOLOGY_DIR.parent.name == 'mtnerve', w.MORPHOLOGY_DIR\n"
        "for name in mtnerve.WALKERS:\n"
        "    env = gym.make(mtnerve.env_id(name))\n"
        "    obs, _ = env.reset(seed=0)\n"
        "    env.step(env.action_space.sample())\n"
        "    assert obs.shape == (env.unwrapped.morphology.obs_dim,)\n"
        "print(mtnerve.__file__)\n"
    )
    where = _run([str(python), "-c", check], tmp_path, env)
    assert str(python.parents[1]) in where  # imported from the fresh venv's site-packages

    config = tmp_path / "tiny.yaml"  # every walker, one env each, two iterations of 16 control steps
    config.write_text(yaml.safe_dump({
        "model": {"kind": "nervenet", "hidden": 16, "propagation_steps": 2, "output_layers": [16], "value_layers": [16]},
        "env": {"envs_per_walker": 1},
        "ppo": {"steps_per_env": 16, "epochs": 1, "minibatch_size": 40},
        "train": {"total_steps": 160, "progress": False, "checkpoint_every": 1},
    }))  # fmt: skip
    mtnerve_cli = python.parent / "mtnerve"
    _run([str(mtnerve_cli), "train", "--config", str(config), "--run-dir", "run"], tmp_path, env)
    rows = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 2 and list((tmp_path / "run" / "checkpoints").glob("ckpt_*.pt"))
