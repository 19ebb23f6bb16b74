"""Shared by every test: torch on one CPU thread for the whole session (restored at its end).

On a small shared machine torch's intra-op threads spin against other processes and make the
tiny convolutions of the tests many times slower. Session scope, so module-scoped fixtures that
train runs (``run_helpers.tiny_runs``) run on one thread too.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
