"""A tiny real store ready for ``materialise_windows``: tables, features, text, windows table.

Written through the real writers (``Store.write_tables``, zarr arrays following
``schemas.layout``, ``embed_actions`` for the text) with the upstream stages committed as their
own stages would commit them. Each builder is a session-scoped fixture returning the function.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from builders.toy import DATASET, DIM, LENGTHS, N_ACTIONS, SPLITS, TEXT_DIM
from pipeline.encoders.text import TextConfig
from pipeline.stages.text import embed_actions
from pipeline.store import StageRecord, Store
from schemas import layout
from schemas.tables import ACTIONS, STEPS, TASKS, VIDEOS, WINDOWS


@dataclass(frozen=True)
class ToyStore:
    store: Store
    features: np.ndarray  # [total_frames, D]
    offsets: np.ndarray  # [V + 1]
    windows: pa.Table
    emb: np.ndarray  # [A, Dt], row = action index


def _lists(rows: list[list[int]]) -> pa.Array:
    return pa.array(rows, pa.list_(pa.int32()))


def _write_base(
    store: Store,
    lengths: list[int],
    splits: list[str],
    n_actions: int = N_ACTIONS,
    dataset: str = DATASET,
) -> None:
    ids = [f"v{i}" for i in range(len(lengths))]
    tasks = pa.table(
        {"task_index": [0, 1], "task_key": ["a", "b"], "name": ["A", "B"]}, schema=TASKS
    )
    actions = pa.table(
        {
            "action_index": list(range(n_actions)),
            "description": [f"step {i}" for i in range(n_actions)],
            "task_index": [[i % 2] for i in range(n_actions)],
            "keys": [[str(i)] for i in range(n_actions)],
        },
        schema=ACTIONS,
    )
    videos = pa.table(
        {
            "video_id": ids,
            "task_index": [i % 2 for i in range(len(ids))],
            "split": splits,
            "n_frames": lengths,
            "fps": [1.0] * len(ids),
            "duration_s": [float(n) for n in lengths],
            "source": [f"{v}.csv" for v in ids],
            "feature_stem": ids,
        },
        schema=VIDEOS,
    )
    steps = pa.table(
        {"video_id": ids, "order": [0] * len(ids), "action_index": [0] * len(ids),
         "start_s": [0.0] * len(ids), "end_s": [1.0] * len(ids)},
        schema=STEPS,
    )  # fmt: skip
    store.write_tables(
        dataset, {"tasks": tasks, "actions": actions, "videos": videos, "steps": steps}
    )
    store.commit(dataset, StageRecord("ingest", {"toy": "1"}, {"split": "given"}))


def _write_features(
    store: Store, lengths: list[int], seed: int = 0, dataset: str = DATASET
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    features = rng.normal(size=(int(offsets[-1]), DIM)).astype(np.float32)
    group = store.group(dataset)
    group.create_array(layout.FEATURES, shape=features.shape, chunks=(16, DIM), dtype="float32")[
        :
    ] = features
    group.create_array(layout.OFFSETS, shape=offsets.shape, dtype="int64")[:] = offsets
    store.commit(dataset, StageRecord("features", {"f": str(seed)}, {}))
    return features, offsets


def _write_windows(
    store: Store,
    lengths: list[int],
    splits: list[str],
    per_video: int,
    horizon: int,
    seed: int = 0,
    dataset: str = DATASET,
) -> pa.Table:
    """``per_video`` windows per video with random valid frames and actions."""
    rng = np.random.default_rng(seed + 1)
    rows: dict[str, list] = {f.name: [] for f in WINDOWS}
    for v, (n, split) in enumerate(zip(lengths, splits, strict=True)):
        for _ in range(per_video):
            s, g = rng.integers(0, n - 2, size=2)
            rows["window_id"].append(len(rows["window_id"]))
            rows["video_id"].append(f"v{v}")
            rows["split"].append(split)
            rows["task_index"].append(v % 2)
            rows["actions"].append(rng.integers(0, N_ACTIONS, horizon).tolist())
            rows["step_start"].append([0] * horizon)
            rows["step_end"].append([1] * horizon)
            rows["pad"].append(0)
            rows["obs_start_frames"].append([int(s), int(s) + 1, int(s) + 2])
            rows["obs_goal_frames"].append([int(g), int(g) + 1, int(g) + 2])
    columns = {k: (_lists(v) if isinstance(v[0], list) else v) for k, v in rows.items()}
    table = pa.table(columns, schema=WINDOWS)
    store.write_tables(dataset, {layout.windows_table("kepp", horizon): table})
    store.commit(dataset, StageRecord(f"windows:kepp_T{horizon}", {}, {"T": horizon, "seed": seed}))
    return table


def _write_text(
    store: Store, tmp: Path, name: str = "import", seed: int = 0, dataset: str = DATASET
) -> np.ndarray:
    emb = np.random.default_rng(seed + 2).normal(size=(N_ACTIONS, TEXT_DIM)).astype(np.float32)
    path = tmp / f"emb_{name}_{seed}.npz"
    np.savez(path, ids=np.arange(1, N_ACTIONS + 1), emb=emb)
    embed_actions(store, TextConfig(dataset, encoder="import", name=name, embeddings=path))
    return emb


def _toy_store(
    root: str | Path,
    tmp: Path,
    per_video: int = 40,
    horizon: int = 3,
    text: bool = True,
    dataset: str = DATASET,
) -> ToyStore:
    """6 videos (4 train, 1 val, 1 test) of 20..45 frames, ``per_video`` windows each."""
    store = Store(root)
    _write_base(store, LENGTHS, SPLITS, dataset=dataset)
    features, offsets = _write_features(store, LENGTHS, dataset=dataset)
    windows = _write_windows(store, LENGTHS, SPLITS, per_video, horizon, dataset=dataset)
    emb = _write_text(store, tmp, dataset=dataset) if text else np.zeros((N_ACTIONS, 0), np.float32)
    return ToyStore(store, features, offsets, windows, emb)


def _expected_obs(toy: ToyStore) -> np.ndarray:
    """[W, 2, 3 * D] computed row by row from the windows table (the slow, obvious way)."""
    video = [int(v[1:]) for v in toy.windows.column("video_id").to_pylist()]
    out = []
    for w, v in enumerate(video):
        pair = []
        for column in ("obs_start_frames", "obs_goal_frames"):
            frames = toy.windows.column(column)[w].as_py()
            pair.append(np.concatenate([toy.features[toy.offsets[v] + f] for f in frames]))
        out.append(np.stack(pair))
    return np.stack(out)


@pytest.fixture(scope="session")
def make_toy_store() -> Callable[..., ToyStore]:
    """``make_toy_store(root, tmp, per_video=40, horizon=3, text=True, dataset=DATASET)``: the
    toy store at ``root`` (text embeddings written under ``tmp``), windows table not materialised.
    """
    return _toy_store


@pytest.fixture(scope="session")
def write_base() -> Callable[..., None]:
    """``write_base(store, lengths, splits, n_actions=N_ACTIONS)``: the four base tables of
    ``len(lengths)`` videos of tasks A and B, committed as an ingest."""
    return _write_base


@pytest.fixture(scope="session")
def write_features() -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    """``write_features(store, lengths, seed=0)``: random [frames, DIM] features and their
    offsets, committed as a features stage; returns both."""
    return _write_features


@pytest.fixture(scope="session")
def write_windows() -> Callable[..., pa.Table]:
    """``write_windows(store, lengths, splits, per_video, horizon, seed=0)``: a committed kepp
    windows table at ``horizon``; returns it."""
    return _write_windows


@pytest.fixture(scope="session")
def write_text() -> Callable[..., np.ndarray]:
    """``write_text(store, tmp, name="import", seed=0)``: random action embeddings imported by
    the text stage; returns them (row = action index)."""
    return _write_text


@pytest.fixture(scope="session")
def expected_obs() -> Callable[[ToyStore], np.ndarray]:
    """``expected_obs(toy)``: the observations the materialised windows of ``toy`` must hold."""
    return _expected_obs
