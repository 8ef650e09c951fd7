"""The suite's own settings (tests/conftest.py) do what they say."""

from pathlib import Path

import gymnasium
import mujoco


def test_mujoco_warnings_leave_no_log_file_in_the_working_directory(tmp_path, monkeypatch):
    """Gymnasium's half_cheetah.xml uses MuJoCo's deprecated ``settotalmass``; compiling it warns, and
    MuJoCo's default handler appends every warning to MUJOCO_LOG.TXT in the working directory (the tests
    left one in the repository root). Under the suite's settings the warning goes to the console only."""
    monkeypatch.chdir(tmp_path)
    xml = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "half_cheetah.xml"
    mujoco.MjModel.from_xml_path(str(xml))
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
