"""Tiny materialised stores and trained runs, made by the real writers and trainer.

The toy store of ``builders.stores`` with its windows materialised by
``pipeline.stages.materialise`` (``build_store`` at T = 3 and T = 4, ``make_windows_store`` at one
horizon), and ``tiny``-preset runs trained on it by ``clad.training.loop.train``: CLAD and, with
``method = "pdpp"``, PDPP. A few optimiser steps each: seconds on a CPU. Each builder is a
session-scoped fixture returning the function.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from builders.stores import _toy_store, _write_base, _write_features, _write_text, _write_windows
from builders.toy import DATASET, LENGTHS, PER_VIDEO, SPLITS
from clad.config import build_config
from clad.training.loop import train
from pipeline.stages.materialise import materialise_windows
from pipeline.store import Store


@dataclass(frozen=True)
class TinyRuns:
    store: Path
    runs: dict[tuple[str, int], Path]  # (method, T) -> run directory


def _build_store(tmp: Path, horizons: tuple[int, ...] = (3, 4)) -> Path:
    root = tmp / "store.zarr"
    toy = _toy_store(root, tmp, per_video=PER_VIDEO, horizon=horizons[0])
    for horizon in horizons[1:]:
        _write_windows(toy.store, LENGTHS, SPLITS, PER_VIDEO, horizon)
    for horizon in horizons:
        materialise_windows(toy.store, DATASET, "kepp", horizon)
    return root


def _train_tiny(store: Path, out: Path, horizon: int, constraint: bool = True) -> Path:
    base = {
        "data": {"store": str(store), "dataset": DATASET, "setting": "kepp", "horizon": horizon},
        "out_dir": str(out),
        "train": {"device": "cpu"},
    }
    method = "clad" if constraint else "pdpp"
    train(build_config("tiny", None, (), base, method=method), report=lambda _: None)
    return out


def _tiny_runs(tmp: Path, horizons: tuple[int, ...] = (3, 4), pdpp: bool = True) -> TinyRuns:
    store = _build_store(tmp, horizons)
    runs = {}
    for horizon in horizons:
        runs["CLAD", horizon] = _train_tiny(store, tmp / f"clad_T{horizon}", horizon)
        if pdpp:
            runs["PDPP", horizon] = _train_tiny(store, tmp / f"pdpp_T{horizon}", horizon, False)
    return TinyRuns(store, runs)


def _windows_store(
    root: Path, horizon: int = 3, per_video: int = 40, splits: list[str] = SPLITS
) -> str:
    """A toy store of 6 videos (default: 4 train, 1 val, 1 test) with materialised windows."""
    store = Store(root / "store.zarr")
    _write_base(store, LENGTHS, splits)
    _write_features(store, LENGTHS)
    _write_windows(store, LENGTHS, splits, per_video, horizon)
    _write_text(store, root)
    materialise_windows(store, DATASET, "kepp", horizon)
    return str(root / "store.zarr")


@pytest.fixture(scope="session")
def build_store() -> Callable[..., Path]:
    """``build_store(tmp, horizons=(3, 4))``: ``tmp / "store.zarr"``, the toy store with
    ``PER_VIDEO`` windows per video at each horizon, materialised."""
    return _build_store


@pytest.fixture(scope="session")
def train_tiny() -> Callable[..., Path]:
    """``train_tiny(store, out, horizon, constraint=True)``: a ``tiny`` CLAD run (PDPP without
    the constraint) trained into ``out``; returns ``out``."""
    return _train_tiny


@pytest.fixture(scope="session")
def make_tiny_runs() -> Callable[..., TinyRuns]:
    """``make_tiny_runs(tmp, horizons=(3, 4), pdpp=True)``: ``build_store``'s store and a CLAD
    (and PDPP) run at each horizon."""
    return _tiny_runs


@pytest.fixture(scope="session")
def make_windows_store() -> Callable[..., str]:
    """``make_windows_store(root, horizon=3, per_video=40, splits=SPLITS)``: the URL of a toy
    store under ``root`` with its windows at ``horizon`` materialised."""
    return _windows_store
