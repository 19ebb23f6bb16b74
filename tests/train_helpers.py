"""Shared by the clad model/training tests: one CPU thread, and a tiny real windows store.

On a small shared machine, torch's intra-op threads spin against other processes and make tiny
convolutions 20x slower; the tests pin one thread (restored afterwards).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from materialise_helpers import DATASET, toy_store

from pipeline.materialise import materialise_windows


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def windows_store(root: Path, horizon: int = 3, per_video: int = 40) -> str:
    """A toy store (6 videos: 4 train, 1 val, 1 test) with materialised windows; its URL."""
    toy = toy_store(root / "store.zarr", root, per_video=per_video, horizon=horizon)
    materialise_windows(toy.store, DATASET, "kepp", horizon)
    return str(root / "store.zarr")
