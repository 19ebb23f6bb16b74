"""The ``transitions`` stage: counts of consecutive action pairs in the train videos' step lists.

Row ``(from_action, to_action, count)`` counts how often ``to_action`` directly follows
``from_action`` in the full step list (file order, as ingest keeps it) of a ``train`` video;
a repeated step counts as a self-loop. Only train videos count, so nothing of the test split
leaks into a planner built on it (KEPP's procedure knowledge graph, SCHEMA's Viterbi matrix).
Pairs that never occur have no row. The steps are the ``steps`` table as it stands: ingest
writes it and ``features import`` rewrites it where feature files carry their own steps (NIV),
so the stage reads ``ingest`` and, once committed, ``features``: either changing makes it out of
date. It runs under the dataset's writer lock.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pyarrow as pa

from pipeline.store import StageRecord, Store
from schemas import StoreError, layout, stages

STAGE = stages.TRANSITIONS
TABLE = "transitions"
SPLIT = "train"


@dataclass(frozen=True)
class TransitionsResult:
    """What the stage wrote (or found up to date)."""

    dataset: str
    n_pairs: int  # rows of the table
    n_self_loops: int
    n_actions: int  # actions that occur in some pair
    n_videos: int  # train videos counted
    skipped: bool  # True when the stored table was already current


def build_transitions(store: Store, dataset: str) -> TransitionsResult:
    """Count the train videos' consecutive action pairs into ``tables/transitions.parquet``."""
    with store.writing(dataset, STAGE):
        ingest = store.stage_digest(dataset, stages.INGEST)
        if ingest is None:
            raise StoreError(
                store.path(dataset, layout.MANIFEST),
                f"no ingest stage: run clad-data ingest for {dataset!r} first",
                stages.INGEST,
            )
        upstream = {stages.INGEST: ingest}
        features = store.stage_digest(dataset, stages.FEATURES)
        if features is not None:
            upstream[stages.FEATURES] = features
        record = StageRecord(
            stage=STAGE,
            inputs={},
            params={"split": SPLIT},
            upstream=upstream,
            outputs=(layout.table_path(dataset, TABLE),),
        )
        train = _train_videos(store, dataset)
        if store.is_current(dataset, record) and store.has_table(dataset, TABLE):
            return _summary(dataset, store.read_table(dataset, TABLE), len(train), skipped=True)
        table = transitions_table(store, dataset, train)
        summary = _summary(dataset, table, len(train), skipped=False)
        report = {
            "pairs": summary.n_pairs,
            "self_loops": summary.n_self_loops,
            "videos": len(train),
        }
        store.uncommit(dataset, STAGE)
        store.write_tables(dataset, {TABLE: table})
        store.commit(dataset, replace(record, report=report))
    return summary


def transitions_table(store: Store, dataset: str, train: set[str]) -> pa.Table:
    """The counts over the step lists of the ``train`` videos, sorted by (from, to)."""
    steps = store.read_table(dataset, "steps")
    n_actions = store.read_table(dataset, "actions").num_rows
    pairs = count_pairs(
        np.asarray(steps["video_id"].to_pylist(), dtype=str),
        steps["order"].to_numpy(),
        steps["action_index"].to_numpy(),
        train,
        n_actions,
    )
    return pa.table(
        {
            "from_action": pa.array(pairs[:, 0], pa.int32()),
            "to_action": pa.array(pairs[:, 1], pa.int32()),
            "count": pa.array(pairs[:, 2], pa.int64()),
        }
    )


def count_pairs(
    video_ids: np.ndarray, order: np.ndarray, actions: np.ndarray, videos: set[str], n_actions: int
) -> np.ndarray:
    """int64 [P, 3] rows (from, to, count) over the step lists of ``videos``, sorted.

    Steps are ordered by (video, order); a pair is two consecutive steps of one video.
    """
    keep = np.isin(video_ids, sorted(videos))
    vid, pos, act = video_ids[keep], order[keep], actions[keep].astype(np.int64)
    sort = np.lexsort((pos, vid))
    vid, act = vid[sort], act[sort]
    same_video = vid[1:] == vid[:-1]
    codes = act[:-1][same_video] * n_actions + act[1:][same_video]
    unique, counts = np.unique(codes, return_counts=True)
    return np.stack([unique // n_actions, unique % n_actions, counts], axis=1).astype(np.int64)


def _train_videos(store: Store, dataset: str) -> set[str]:
    videos = store.read_table(dataset, "videos")
    ids, splits = videos["video_id"].to_pylist(), videos["split"].to_pylist()
    train = {v for v, split in zip(ids, splits, strict=True) if split == SPLIT}
    if not train:
        raise StoreError(store.table_path(dataset, "videos"), "no train videos to count", "split")
    return train


def _summary(dataset: str, table: pa.Table, n_videos: int, skipped: bool) -> TransitionsResult:
    src, dst = table["from_action"].to_numpy(), table["to_action"].to_numpy()
    return TransitionsResult(
        dataset=dataset,
        n_pairs=table.num_rows,
        n_self_loops=int((src == dst).sum()),
        n_actions=len(np.union1d(src, dst)),
        n_videos=n_videos,
        skipped=skipped,
    )
