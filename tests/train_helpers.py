"""Shared by the clad model/training tests: a tiny real windows store."""

from __future__ import annotations

from pathlib import Path

from materialise_helpers import (
    DATASET,
    write_base,
    write_features,
    write_text,
    write_windows,
)

from pipeline.stages.materialise import materialise_windows
from pipeline.store import Store

LENGTHS = [20, 25, 30, 35, 40, 45]
WITH_VAL = ["train", "train", "val", "train", "test", "train"]


def windows_store(
    root: Path, horizon: int = 3, per_video: int = 40, splits: list[str] = WITH_VAL
) -> str:
    """A toy store of 6 videos (default: 4 train, 1 val, 1 test) with materialised windows."""
    store = Store(root / "store.zarr")
    write_base(store, LENGTHS, splits)
    write_features(store, LENGTHS)
    write_windows(store, LENGTHS, splits, per_video, horizon)
    write_text(store, root)
    materialise_windows(store, DATASET, "kepp", horizon)
    return str(root / "store.zarr")
