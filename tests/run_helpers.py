"""Tiny trained runs for the evaluation and planning tests, made by the real writers and trainer.

A toy store (``materialise_helpers.toy_store``) with windows at T = 3 and T = 4, materialised by
``pipeline.stages.materialise``, and ``tiny``-preset runs trained on it by ``clad.training.loop.train``: CLAD and,
with ``method = "pdpp"``, PDPP. A few optimiser steps each: seconds on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from materialise_helpers import DATASET, toy_store, write_windows

from clad.config import build_config
from clad.training.loop import train
from pipeline.stages.materialise import materialise_windows

LENGTHS = [20, 25, 30, 35, 40, 45]
SPLITS = ["train", "train", "val", "train", "test", "train"]
PER_VIDEO = 12  # windows per video: 12 test windows per horizon


@dataclass(frozen=True)
class TinyRuns:
    store: Path
    runs: dict[tuple[str, int], Path]  # (method, T) -> run directory


def build_store(tmp: Path, horizons: tuple[int, ...] = (3, 4)) -> Path:
    root = tmp / "store.zarr"
    toy = toy_store(root, tmp, per_video=PER_VIDEO, horizon=horizons[0])
    for horizon in horizons[1:]:
        write_windows(toy.store, LENGTHS, SPLITS, PER_VIDEO, horizon)
    for horizon in horizons:
        materialise_windows(toy.store, DATASET, "kepp", horizon)
    return root


def train_tiny(store: Path, out: Path, horizon: int, constraint: bool = True) -> Path:
    base = {
        "data": {"store": str(store), "dataset": DATASET, "setting": "kepp", "horizon": horizon},
        "out_dir": str(out),
        "train": {"device": "cpu"},
    }
    method = "clad" if constraint else "pdpp"
    train(build_config("tiny", None, (), base, method=method), report=lambda _: None)
    return out


def tiny_runs(tmp: Path, horizons: tuple[int, ...] = (3, 4), pdpp: bool = True) -> TinyRuns:
    store = build_store(tmp, horizons)
    runs = {}
    for horizon in horizons:
        runs["CLAD", horizon] = train_tiny(store, tmp / f"clad_T{horizon}", horizon)
        if pdpp:
            runs["PDPP", horizon] = train_tiny(store, tmp / f"pdpp_T{horizon}", horizon, False)
    return TinyRuns(store, runs)
