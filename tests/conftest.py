"""Shared by every test: the builders' fixtures, and torch on one CPU thread for the session.

The fixtures of ``tests/builders`` (tiny real stores, runs and feature files; see its
``__init__``) are loaded here as plugins, so every test folder can request them.

On a small shared machine torch's intra-op threads spin against other processes and make the
tiny convolutions of the tests many times slower. Session scope (restored at its end), so
module-scoped fixtures that train runs (``make_tiny_runs``) run on one thread too.
"""

from __future__ import annotations

import pytest

pytest_plugins = ["builders.stores", "builders.runs", "builders.features"]


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
