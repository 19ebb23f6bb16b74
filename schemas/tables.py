"""Arrow schemas of the store's tables (the contract between ``pipeline`` and ``clad``).

Each table lives at ``<store>/<dataset>/tables/<name>.parquet`` and carries the dataset name
and ``SCHEMA_VERSION`` in its schema metadata (keys ``clad.dataset``, ``clad.schema_version``).
"""

from __future__ import annotations

import pyarrow as pa

SCHEMA_VERSION = "1.0"

META_DATASET = b"clad.dataset"
META_VERSION = b"clad.schema_version"

SPLITS = ("train", "val", "test")

TASKS = pa.schema(
    [
        pa.field("task_index", pa.int32(), nullable=False),  # 0..C-1
        pa.field("task_key", pa.string(), nullable=False),  # native id (CrossTask "23521")
        pa.field("name", pa.string(), nullable=False),
    ]
)

ACTIONS = pa.schema(
    [
        pa.field("action_index", pa.int32(), nullable=False),  # 0..A-1
        pa.field("description", pa.string(), nullable=False),
        pa.field("task_index", pa.list_(pa.int32()), nullable=False),  # tasks that use it
        pa.field("keys", pa.list_(pa.string()), nullable=False),  # native step keys
    ]
)

VIDEOS = pa.schema(
    [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("task_index", pa.int32(), nullable=False),
        pa.field("split", pa.string(), nullable=False),  # train / val / test
        pa.field("n_frames", pa.int32(), nullable=True),  # known once features are imported
        pa.field("fps", pa.float32(), nullable=False),  # feature frames per second
        pa.field("duration_s", pa.float64(), nullable=True),
        pa.field("source", pa.string(), nullable=False),  # the annotation file, relative to --raw
        # stem of the released per-video feature file (CrossTask "<task>_<vid>", COIN
        # "<Class>_<recipe_type>_<vid>", NIV "<task>_<NNNN>"), so import needs no dataset logic
        pa.field("feature_stem", pa.string(), nullable=False),
    ]
)

STEPS = pa.schema(
    [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("order", pa.int32(), nullable=False),  # 0-based position in file order
        pa.field("action_index", pa.int32(), nullable=False),
        pa.field("start_s", pa.float64(), nullable=False),
        pa.field("end_s", pa.float64(), nullable=False),
    ]
)

WINDOWS = pa.schema(
    [
        pa.field("window_id", pa.int64(), nullable=False),
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("task_index", pa.int32(), nullable=False),
        pa.field("actions", pa.list_(pa.int32()), nullable=False),  # length T
        pa.field("step_start", pa.list_(pa.int32()), nullable=False),  # frames, length T
        pa.field("step_end", pa.list_(pa.int32()), nullable=False),  # frames, length T
        pa.field("pad", pa.int8(), nullable=False),  # steps added by left padding
        pa.field("obs_start_frames", pa.list_(pa.int32()), nullable=False),  # M frames of o_s
        pa.field("obs_goal_frames", pa.list_(pa.int32()), nullable=False),  # M frames of o_g
    ]
)

# Videos a windows stage dropped, with the rule that dropped them (never silently lost).
WINDOW_DROPS = pa.schema(
    [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("reason", pa.string(), nullable=False),
    ]
)

# Counts of consecutive action pairs in the full step lists of the train videos (self-loops
# kept): the procedure knowledge graph of KEPP and the transition matrix of SCHEMA's Viterbi.
TRANSITIONS = pa.schema(
    [
        pa.field("from_action", pa.int32(), nullable=False),
        pa.field("to_action", pa.int32(), nullable=False),
        pa.field("count", pa.int64(), nullable=False),  # >= 1; absent pairs have no row
    ]
)
# Which train videos a transitions table counts (its metadata key ``clad.videos``): "train" all
# of them; "features" those with features (SCHEMA's matrix: its loader skips a video whose
# feature file is missing); "kept" those with features that the dataset's drop rule keeps, i.e.
# the videos that have windows under docs/design.md §3 (KEPP's graph: 1,921 of CrossTask's
# 1,943 PDPP train videos). A table without the key counted "train".
TRANSITION_VIDEOS_KEY = "videos"
TRANSITION_VIDEOS = ("train", "features", "kept")

# Optional columns, added after schema 1.0. A table written before them lacks them and stays
# valid (each comment says how a reader falls back); when present they are checked like the rest.
# videos.list_position: the video's position in the published split list that assigned it
# (PDPP's train_list.json, ...), null where no list did. KEPP builds its graph by scanning its
# train list in this order; without the column the videos table's order stands in.
LIST_POSITION = pa.field("list_position", pa.int32(), nullable=True)
# transitions.first_seen: 0-based rank of the pair's first occurrence, scanning the counted
# videos in list order and each video's steps in file order. KEPP's search visits an action's
# successors in the order their edges were first seen, so its ties between equally probable
# walks follow this rank. Without the column: (from_action, to_action) order.
FIRST_SEEN = pa.field("first_seen", pa.int64(), nullable=False)
OPTIONAL_COLUMNS: dict[str, tuple[pa.Field, ...]] = {
    "videos": (LIST_POSITION,),
    "transitions": (FIRST_SEEN,),
}

# The texts behind states/<name> (table state_descriptions_<name>): SCHEMA's per-step "before" and
# "after" state descriptions and its one-line step description. One row per (action, task-step,
# kind, position): an action merged from several task-steps keeps the texts of each.
STATE_KINDS = ("description", "before", "after")
STATE_DESCRIPTIONS = pa.schema(
    [
        pa.field("action_index", pa.int32(), nullable=False),
        pa.field("task_index", pa.int32(), nullable=False),  # the task of the task-step
        pa.field("kind", pa.string(), nullable=False),  # one of STATE_KINDS
        pa.field("position", pa.int8(), nullable=False),  # 0..2 (description: 0)
        pa.field("text", pa.string(), nullable=False),
    ]
)

# Metadata key of the videos table naming the dataset's video drop rule for windows
# (docs/design.md §3): "any_start_beyond" (CrossTask: a step starts at or after n_frames),
# "last_end_beyond" (COIN: ceil(last end) > n_frames), "none" (only missing features drop).
DROP_RULE_KEY = "drop_rule"
DROP_RULES = ("any_start_beyond", "last_end_beyond", "none")
# Metadata key of the videos table naming how the ``schema`` windows setting turns step times
# into frames, as SCHEMA's loader for the dataset does: "half_even" (numpy's round: CrossTask),
# "truncate" (int(): COIN, NIV, and any other dataset). Written by ingest (tables version 3).
SCHEMA_ROUNDING_KEY = "schema_rounding"

BASE_TABLES: dict[str, pa.Schema] = {
    "tasks": TASKS,
    "actions": ACTIONS,
    "videos": VIDEOS,
    "steps": STEPS,
}
# tables a later stage adds; validated when present, never required
STAGE_TABLES: dict[str, pa.Schema] = {"transitions": TRANSITIONS}


def optional_columns(table_name: str) -> tuple[pa.Field, ...]:
    """The optional columns of a table name (none for most)."""
    return OPTIONAL_COLUMNS.get(table_name, ())


def schema_for(table_name: str) -> pa.Schema:
    """The contract schema for a table name (``windows_kepp_T3`` maps to ``WINDOWS``)."""
    if table_name in BASE_TABLES:
        return BASE_TABLES[table_name]
    if table_name in STAGE_TABLES:
        return STAGE_TABLES[table_name]
    if table_name.startswith("windows_"):
        return WINDOW_DROPS if table_name.endswith("_drops") else WINDOWS
    if table_name.startswith("state_descriptions_"):  # one per states/<name> (layout)
        return STATE_DESCRIPTIONS
    raise KeyError(f"no schema for table {table_name!r}")


def with_metadata(
    schema: pa.Schema, dataset: str, extra: dict[str, str] | None = None
) -> pa.Schema:
    """The schema with the dataset name, the schema version and ``extra`` in its metadata."""
    meta = {META_DATASET: dataset.encode(), META_VERSION: SCHEMA_VERSION.encode()}
    for key, value in (extra or {}).items():
        meta[f"clad.{key}".encode()] = str(value).encode()
    return schema.with_metadata(meta)
