"""The ``transitions`` stage: counts of consecutive action pairs in the train videos' step lists.

One row ``(from_action, to_action, count, first_seen)`` per pair that occurs. Only train videos
count (which ones: ``videos``), so nothing of the test split leaks into KEPP's graph or SCHEMA's
Viterbi matrix. Details: docs/data.md#transitions.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pyarrow as pa

from pipeline.curation import KEPT, drop_reasons, step_frames
from pipeline.stages.windows import drop_rule, step_lists
from pipeline.store import StageRecord, Store
from schemas import StoreError, layout, stages
from schemas.tables import FIRST_SEEN, LIST_POSITION, TRANSITION_VIDEOS, TRANSITION_VIDEOS_KEY

STAGE = stages.TRANSITIONS
TABLE = "transitions"
SPLIT = "train"
# Bump when the table changes for the same inputs. 2: first_seen, the list-order scan, videos.
VERSION = 2


@dataclass(frozen=True)
class TransitionsResult:
    """What the stage wrote (or found up to date)."""

    dataset: str
    n_pairs: int  # rows of the table
    n_self_loops: int
    n_actions: int  # actions that occur in some pair
    n_videos: int  # train videos counted
    skipped: bool  # True when the stored table was already current
    videos: str = "train"  # which train videos counted (TRANSITION_VIDEOS)


def build_transitions(store: Store, dataset: str, videos: str = "train") -> TransitionsResult:
    """Count the ``videos`` train videos' consecutive action pairs into
    ``tables/transitions.parquet``."""
    if videos not in TRANSITION_VIDEOS:
        raise ValueError(f"videos {videos!r}: expected one of {', '.join(TRANSITION_VIDEOS)}")
    with store.writing(dataset, STAGE):
        record = _stage_record(store, dataset, videos)
        counted = counted_videos(store, dataset, videos)
        if store.is_current(dataset, record) and store.has_table(dataset, TABLE):
            table = store.read_table(dataset, TABLE)
            return _summary(dataset, table, len(counted), True, videos)
        table = transitions_table(store, dataset, counted)
        summary = _summary(dataset, table, len(counted), False, videos)
        report = {
            "pairs": summary.n_pairs,
            "self_loops": summary.n_self_loops,
            "videos": len(counted),
        }
        store.uncommit(dataset, STAGE)
        store.write_tables(
            dataset, {TABLE: table}, extra_metadata={TABLE: {TRANSITION_VIDEOS_KEY: videos}}
        )
        store.commit(dataset, replace(record, report=report))
    return summary


def _stage_record(store: Store, dataset: str, videos: str) -> StageRecord:
    ingest = store.stage_digest(dataset, stages.INGEST)
    if ingest is None:
        raise StoreError(
            store.path(dataset, layout.MANIFEST),
            f"no ingest stage: run clad-data ingest for {dataset!r} first",
            stages.INGEST,
        )
    upstream = {stages.INGEST: ingest}
    if videos == "train":
        features = store.stage_digest(dataset, stages.FEATURES)
    else:  # the feature lengths decide which videos count: they must be of this ingest
        features = store.require_fresh(dataset, stages.FEATURES, "clad-data features import")
    if features is not None:
        upstream[stages.FEATURES] = features
    return StageRecord(
        stage=STAGE,
        inputs={},
        params={"split": SPLIT, "videos": videos, "version": VERSION},
        upstream=upstream,
        outputs=(layout.table_path(dataset, TABLE),),
    )


def transitions_table(store: Store, dataset: str, counted: list[str]) -> pa.Table:
    """The counts over the step lists of the ``counted`` videos (in scan order), sorted by
    (from, to)."""
    steps = store.read_table(dataset, "steps")
    n_actions = store.read_table(dataset, "actions").num_rows
    pairs = count_pairs(
        np.asarray(steps["video_id"].to_pylist(), dtype=str),
        steps["order"].to_numpy(),
        steps["action_index"].to_numpy(),
        counted,
        n_actions,
    )
    return pa.table(
        {
            "from_action": pa.array(pairs[:, 0], pa.int32()),
            "to_action": pa.array(pairs[:, 1], pa.int32()),
            "count": pa.array(pairs[:, 2], pa.int64()),
            FIRST_SEEN.name: pa.array(pairs[:, 3], pa.int64()),
        }
    )


def count_pairs(
    video_ids: np.ndarray,
    order: np.ndarray,
    actions: np.ndarray,
    videos: list[str],
    n_actions: int,
) -> np.ndarray:
    """int64 [P, 4] rows (from, to, count, first_seen) over the step lists of ``videos``,
    sorted by (from, to).

    Steps are scanned video by video in the order of ``videos``, each by ``order``; a pair is
    two consecutive steps of one video; ``first_seen`` ranks the pairs by their first
    occurrence in that scan.
    """
    rank_of = {video: i for i, video in enumerate(videos)}
    rank = np.array([rank_of.get(v, -1) for v in video_ids.tolist()], dtype=np.int64)
    keep = rank >= 0
    rank, pos, act = rank[keep], order[keep], actions[keep].astype(np.int64)
    scan = np.lexsort((pos, rank))
    rank, act = rank[scan], act[scan]
    same_video = rank[1:] == rank[:-1]
    codes = act[:-1][same_video] * n_actions + act[1:][same_video]
    unique, first, counts = np.unique(codes, return_index=True, return_counts=True)
    first_seen = np.argsort(np.argsort(first, kind="stable"), kind="stable")
    rows = [unique // n_actions, unique % n_actions, counts, first_seen]
    return np.stack(rows, axis=1).astype(np.int64)


def counted_videos(store: Store, dataset: str, videos: str) -> list[str]:
    """The train videos a ``videos`` table counts, in scan order (list position, then the
    videos table's order)."""
    table = store.read_table(dataset, "videos")
    keep = np.asarray(table["split"].to_pylist()) == SPLIT
    if videos != "train":
        n_frames = table["n_frames"].fill_null(0).to_numpy().astype(np.int64)
        keep &= n_frames > 0
    if videos == "kept":
        lists = step_lists(store, dataset, table, store.read_table(dataset, "steps"))
        frames = step_frames(lists.start, lists.end)
        rule = drop_rule(store, dataset)
        keep &= drop_reasons(lists.offsets, frames, n_frames, rule) == KEPT
    if not keep.any():
        path = store.table_path(dataset, "videos")
        raise StoreError(path, f"no train videos to count (videos: {videos})", "split")
    rows = np.flatnonzero(keep)
    if LIST_POSITION.name in table.schema.names:  # unlisted videos after the listed ones
        unlisted = np.iinfo(np.int32).max
        position = table[LIST_POSITION.name].fill_null(unlisted).to_numpy()[rows]
        rows = rows[np.lexsort((rows, position))]
    ids = table["video_id"].to_pylist()
    return [ids[i] for i in rows]


def _summary(
    dataset: str, table: pa.Table, n_videos: int, skipped: bool, videos: str
) -> TransitionsResult:
    src, dst = table["from_action"].to_numpy(), table["to_action"].to_numpy()
    return TransitionsResult(
        dataset=dataset,
        n_pairs=table.num_rows,
        n_self_loops=int((src == dst).sum()),
        n_actions=len(np.union1d(src, dst)),
        n_videos=n_videos,
        skipped=skipped,
        videos=videos,
    )
