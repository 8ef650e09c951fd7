"""Suite-wide settings: headless rendering and no wandb unless the caller set them (so a test file also
runs alone under plain ``pytest``: conftest is imported before MuJoCo is), and one torch thread (the
tests' networks are tiny, and several intra-op threads stall badly on a busy 2-core machine), restored
after the session."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
