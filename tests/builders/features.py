"""Tiny real inputs for the feature-import tests: S3D-format files and the base tables.

Each builder is a session-scoped fixture returning the function.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from pipeline.store import StageRecord, Store
from schemas.tables import ACTIONS, STEPS, TASKS, VIDEOS


def _write_s3d(path: Path, frames: np.ndarray, steps: dict | None = None) -> Path:
    """A released-style feature file: a pickled dict saved with ``np.save``."""
    record = {"frames_features": frames, **(steps or {})}
    np.save(path, np.array(record, dtype=object), allow_pickle=True)
    return path


def _frames_for(row: int, n_frames: int, dim: int) -> np.ndarray:
    """Deterministic, distinct frames for video ``row`` (so misplaced rows are caught)."""
    base = np.arange(n_frames * dim, dtype=np.float32).reshape(n_frames, dim) / 1000.0
    return base + np.float32(row * 10)


def _write_tables(store: Store, dataset: str, lengths: list[int], n_actions: int = 4) -> list[str]:
    """Base tables for ``len(lengths)`` videos of one task, two steps each; commit an ingest."""
    ids = [f"v{i:03d}" for i in range(len(lengths))]
    tasks = pa.table({"task_index": [0], "task_key": ["t0"], "name": ["task"]}, schema=TASKS)
    actions = pa.table(
        {
            "action_index": list(range(n_actions)),
            "description": [f"step {a}" for a in range(n_actions)],
            "task_index": [[0]] * n_actions,
            "keys": [[f"t0_{a + 1}"] for a in range(n_actions)],
        },
        schema=ACTIONS,
    )
    videos = pa.table(
        {
            "video_id": ids,
            "task_index": [0] * len(ids),
            "split": ["train" if i % 2 == 0 else "test" for i in range(len(ids))],
            "n_frames": pa.nulls(len(ids), pa.int32()),
            "fps": [1.0] * len(ids),
            "duration_s": [float(n) for n in lengths],
            "source": [f"annotations/{v}.csv" for v in ids],
            "feature_stem": [f"t0_{v}" for v in ids],
        },
        schema=VIDEOS,
    )
    steps = pa.table(
        {
            "video_id": [v for v in ids for _ in range(2)],
            "order": [0, 1] * len(ids),
            "action_index": [0, 1] * len(ids),
            "start_s": [0.5, 2.25] * len(ids),
            "end_s": [2.0, 3.75] * len(ids),
        },
        schema=STEPS,
    )
    tables = {"tasks": tasks, "actions": actions, "videos": videos, "steps": steps}
    store.write_tables(dataset, tables, extra_metadata={"videos": {"drop_rule": "none"}})
    store.commit(dataset, StageRecord("ingest", inputs={"raw": "fixture"}, params={"n": len(ids)}))
    return ids


def _write_files(source: Path, lengths: list[int], dim: int = 8) -> dict[str, np.ndarray]:
    """One S3D-format file per video (lengths 0: no file); returns stem -> frames."""
    source.mkdir(parents=True, exist_ok=True)
    written = {}
    for row, n in enumerate(lengths):
        if n:
            stem = f"t0_v{row:03d}"
            written[stem] = _frames_for(row, n, dim)
            _write_s3d(source / f"{stem}.npy", written[stem])
    return written


class RunsCode:
    """What a malicious feature file holds: unpickling it would call ``os.system``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def _write_malicious(path: Path, marker: Path) -> Path:
    """A feature file whose pickle would create ``marker`` if anything unpickled it freely."""
    payload = {"frames_features": _frames_for(0, 3, 8), "x": RunsCode(marker)}
    np.save(path, np.array(payload, dtype=object), allow_pickle=True)
    return path


@pytest.fixture(scope="session")
def write_s3d() -> Callable[..., Path]:
    """``write_s3d(path, frames, steps=None)``: a released-style feature file; returns ``path``."""
    return _write_s3d


@pytest.fixture(scope="session")
def frames_for() -> Callable[[int, int, int], np.ndarray]:
    """``frames_for(row, n_frames, dim)``: deterministic, distinct float32 frames of a video."""
    return _frames_for


@pytest.fixture(scope="session")
def write_tables() -> Callable[..., list[str]]:
    """``write_tables(store, dataset, lengths, n_actions=4)``: the base tables of one task's
    videos (no lengths yet), committed as an ingest; returns the video ids."""
    return _write_tables


@pytest.fixture(scope="session")
def write_files() -> Callable[..., dict[str, np.ndarray]]:
    """``write_files(source, lengths, dim=8)``: one S3D-format file per video of ``write_tables``
    (none for length 0); returns stem -> frames."""
    return _write_files


@pytest.fixture(scope="session")
def write_malicious() -> Callable[[Path, Path], Path]:
    """``write_malicious(path, marker)``: a feature file whose pickle would create ``marker``."""
    return _write_malicious


@pytest.fixture(scope="session")
def runs_code() -> Callable[[Path], RunsCode]:
    """``runs_code(marker)``: an object whose unpickling would call ``os.system`` (``touch
    marker``), for a hostile pickle of one's own."""
    return RunsCode
