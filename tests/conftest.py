"""Suite-wide settings: headless rendering and no wandb unless the caller set them (so a test file also
runs alone under plain ``pytest``: conftest is imported before MuJoCo is), and one torch thread (the
tests' networks are tiny, and several intra-op threads stall badly on a busy 2-core machine), restored
after the session. MuJoCo's warnings (the tests drive bodies into unstable states on purpose) go to the
console only: by default MuJoCo also appends them to ``MUJOCO_LOG.TXT`` in the working directory, which
left that file in the repository root."""

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "disabled")

import mujoco  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

if hasattr(mujoco, "MjLogConfig"):  # MuJoCo 4
    _log = mujoco.MjLogConfig.get()
    _log.logto_file = False
    mujoco.MjLogConfig.set(_log)
else:  # MuJoCo 3: a warning handler of our own replaces the default one, which writes the file
    mujoco.set_mju_user_warning(lambda msg: print(f"MuJoCo warning: {msg}", file=sys.stderr))


@pytest.fixture(autouse=True, scope="session")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
