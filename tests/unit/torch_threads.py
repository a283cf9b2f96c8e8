"""A fixture for the model tests: one torch thread (on the shared 2-core machine two threads
spin against other jobs). Test modules opt in with ``from torch_threads import one_torch_thread``."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
