"""Suite-wide settings: one torch thread (the tests' networks are tiny, and several intra-op threads
stall badly on a busy 2-core machine), restored after the session."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
