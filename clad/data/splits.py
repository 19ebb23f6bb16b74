"""Which windows train and which select the model: a validation split carved from train.

By default a seeded fraction of the train *videos* (not windows: windows of one video overlap)
becomes validation; with ``data.val_source = "store"`` the store's own ``val`` split is used when it
has one. The default carves because a store's ``val`` can be a handful of leftovers (CrossTask's
two annotated videos in no PDPP list). The test split is never opened here, but for
``train.select = "test-peer"``: the peers' protocol, which selects on the whole test split.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from clad.config import DataConfig, DataDims, TrainConfig
from schemas import StoreError

if TYPE_CHECKING:
    from clad.data.windows import WindowStore


@dataclass(frozen=True)
class TrainSplits:
    ws: WindowStore
    train: np.ndarray  # window indices
    val: np.ndarray
    val_subset: np.ndarray  # the fixed part of val sampled for model selection
    val_source: str  # "store" or "carved"


def open_windows(data: DataConfig) -> WindowStore:
    """Open the windows of ``data`` (dataset, setting, horizon) in the store."""
    from clad.data.windows import WindowStore

    return WindowStore.open(
        data.store,
        data.dataset,
        data.setting,
        data.horizon,
        memory_limit_bytes=data.memory_limit_bytes or None,
        allow_stale=data.allow_stale,
    )


def data_dims(ws: WindowStore) -> DataDims:
    m = ws.meta
    return DataDims(
        n_tasks=int(m.n_tasks),
        n_actions=int(m.n_actions),
        obs_dim=int(m.obs_dim),
        text_dim=int(m.text_dim),
        horizon=int(m.horizon),
        m_frames=int(m.m_frames),
    )


def select_splits(ws: WindowStore, data: DataConfig, train: TrainConfig) -> TrainSplits:
    """The splits of ``train.select``: ``val`` carves (:func:`carve_splits`); ``test-peer``
    trains on every train window and selects on every test window, as the peers' code does;
    ``last`` trains on every train window and selects nothing."""
    if train.select == "val":
        return carve_splits(ws, data, train.val_windows)
    rows = np.asarray(ws.split("train"))
    if len(rows) == 0:
        raise StoreError(data.store, f"{data.dataset}: no train windows", "split")
    chosen = np.empty(0, np.int64)
    if train.select == "test-peer":
        chosen = np.asarray(ws.split("test"))
        if len(chosen) == 0:
            raise StoreError(data.store, f"{data.dataset}: --select test-peer needs test windows")
    return TrainSplits(ws, rows, chosen, chosen, f"test ({train.select})")


def carve_splits(ws: WindowStore, data: DataConfig, val_windows: int) -> TrainSplits:
    """Train / val window indices; ``val_windows`` > 0 bounds the selection subset."""
    train = np.asarray(ws.split("train"))
    val = np.asarray(ws.split("val")) if data.val_source == "store" else np.empty(0, np.int64)
    source = "store"
    rng = np.random.default_rng(data.val_seed)
    if len(val) == 0:
        videos = np.asarray(ws.video_ids())[train]
        unique = np.unique(videos)
        n_val = max(1, round(len(unique) * data.val_fraction))
        if n_val >= len(unique):
            raise StoreError(
                data.store, f"{len(unique)} train videos: too few to carve val", "split"
            )
        is_val = np.isin(videos, rng.choice(unique, n_val, replace=False))
        train, val, source = train[~is_val], train[is_val], "carved"
    if len(train) == 0:
        raise StoreError(data.store, f"{data.dataset}: no train windows", "split")
    subset = val
    if 0 < val_windows < len(val):
        subset = np.sort(rng.choice(val, val_windows, replace=False))
    return TrainSplits(ws, train, val, subset, source)
