"""The windows stage: read a dataset's steps and videos, apply ``pipeline.curation``, write tables.

It writes ``windows_<setting>_T<N>`` (one row per window, ``schemas.tables.WINDOWS``) and the
sidecar ``windows_<setting>_T<N>_drops`` (every video that gave no windows, with its reason), then
commits the manifest stage ``windows:<setting>_T<N>``. The ``schema`` setting applies SCHEMA's
rules (``curation.make_schema_windows``) with the rounding the videos table's metadata names
(``schema_rounding``), in place of the dataset's drop rule. Feature lengths come from the videos
table's ``n_frames`` (filled by the features stage) or, for a dry run, from a JSON file mapping
video id to n_frames, where a video absent from the mapping has no features. Without
``--frames`` the features stage must be committed and of the current ingest (else the lengths
would be an earlier ingest's): that is checked before anything is written.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.curation import (
    KEPT,
    NO_FRAME,
    ROUNDINGS,
    RULES_VERSION,
    Windows,
    make_schema_windows,
    make_windows,
)
from pipeline.store import StageRecord, Store, hash_files
from schemas import SPLITS, InputError, SchemaError, StoreError, stages
from schemas.layout import (
    HORIZONS,
    M_FRAMES,
    SCHEMA,
    SETTINGS,
    drops_table,
    horizon_message,
    windows_name,
    windows_table,
)
from schemas.tables import DROP_RULE_KEY, DROP_RULES, SCHEMA_ROUNDING_KEY, WINDOW_DROPS, WINDOWS


@dataclass(frozen=True)
class WindowsConfig:
    """Settings of one windows run (saved in the manifest)."""

    dataset: str  # dataset name in the store
    setting: str  # pdpp, kepp, fmb (docs/design.md §3) or schema (SCHEMA's curation)
    horizon: int  # T, the plan length; one of schemas.layout.HORIZONS
    frames: Path | None = None  # JSON {video_id: n_frames} instead of imported features
    force: bool = False  # rebuild even when the stage is up to date

    def __post_init__(self) -> None:
        if self.setting not in SETTINGS:
            raise ValueError(f"setting {self.setting!r}: expected one of {', '.join(SETTINGS)}")
        if self.horizon not in HORIZONS:
            raise ValueError(horizon_message(self.horizon))

    @property
    def name(self) -> str:
        return windows_name(self.setting, self.horizon)

    @property
    def tables(self) -> tuple[str, str]:
        """The windows table and its drops sidecar."""
        return windows_table(self.setting, self.horizon), drops_table(self.setting, self.horizon)

    @property
    def stage(self) -> str:
        return stages.windows_stage(self.setting, self.horizon)

    def to_json(self) -> dict[str, Any]:
        return {
            "setting": self.setting,
            "T": self.horizon,
            "M": M_FRAMES,
            "rules_version": RULES_VERSION,
            "frames": self.frames is not None,
        }


@dataclass(frozen=True)
class SplitSummary:
    """What one split gave."""

    videos: int
    kept: int
    windows: int
    dropped: dict[str, int] = field(default_factory=dict)  # reason -> videos


@dataclass(frozen=True)
class WindowsResult:
    """What a windows run wrote (or found up to date)."""

    table: str  # windows table name
    drops: str  # drops table name
    n_windows: int
    n_clamped_ends: int  # step ends the clamp moved, kept videos only
    splits: dict[str, SplitSummary]
    up_to_date: bool  # nothing was rewritten
    n_dropped_windows: int = 0  # single windows dropped (schema: a step past the features)


@dataclass(frozen=True)
class PlannedWindows:
    """A windows run computed in memory, not yet written (``write_windows`` writes it)."""

    config: WindowsConfig
    record: StageRecord
    result: WindowsResult
    tables: dict[str, pa.Table]  # windows and drops tables; empty when up to date
    metadata: dict[str, str]


def build_windows(store: Store, config: WindowsConfig) -> WindowsResult:
    """Build (or find up to date) the windows and drops tables of one setting and horizon."""
    with store.writing(config.dataset, config.stage):
        return write_windows(store, plan_windows(store, config))


def run_windows(
    store: Store, configs: list[WindowsConfig], text_encoder: str | None = None
) -> list[tuple[WindowsResult, Any]]:
    """The ``windows`` command: every horizon's tables, then (with imported features, no
    ``--frames``) its materialised arrays; returns (windows result, materialise result or None).

    Under one writer lock, every horizon is planned and every precondition checked (fresh
    features and text, frame rows, train windows for the min-max) before the first write, so a
    failing run leaves the store as it was.
    """
    from pipeline.stages.materialise import (
        check_materialisable,
        materialise_windows,
        pick_text_encoder,
    )

    dataset, materialise = configs[0].dataset, configs[0].frames is None
    with store.writing(
        dataset, stages.stage_name(stages.WINDOWS, ",".join(c.name for c in configs))
    ):
        encoder = pick_text_encoder(store, dataset, text_encoder) if materialise else None
        planned = [plan_windows(store, config) for config in configs]
        if materialise:
            for plan in planned:
                name = plan.config.tables[0]
                table = plan.tables.get(name) or store.read_table(dataset, name)
                check_materialisable(
                    store, dataset, plan.config.setting, plan.config.horizon, table, encoder
                )
        done = []
        for plan in planned:
            result = write_windows(store, plan)
            arrays = None
            if materialise:
                config = plan.config
                arrays = materialise_windows(
                    store, dataset, config.setting, config.horizon, encoder, config.force
                )
            done.append((result, arrays))
        return done


def plan_windows(store: Store, config: WindowsConfig) -> PlannedWindows:
    """Read, check and compute a windows run in memory; nothing is written."""
    record = _stage_record(store, config)
    names, ds = config.tables, config.dataset
    if (
        not config.force
        and store.is_current(ds, record)
        and all(store.has_table(ds, n) for n in names)
    ):
        stored = store.table_metadata(ds, names[0])
        videos, table, drops = (store.read_table(ds, t) for t in ("videos", *names))
        counts = int(stored["n_clamped_ends"]), int(stored.get("n_dropped_windows", 0))
        result = _result(videos, table, drops, names, *counts, up_to_date=True)
        return PlannedWindows(config, record, result, {}, {})
    videos = store.read_table(ds, "videos")
    steps = store.read_table(ds, "steps")
    n_frames = _n_frames(config, videos)
    rule = schema_rounding(store, ds) if config.setting == SCHEMA else drop_rule(store, ds)
    windows = _apply_rules(store, ds, videos, steps, n_frames, rule, config)
    counts = int(windows.end_clamped.sum()), windows.dropped_windows
    key = "rounding" if config.setting == SCHEMA else "drop_rule"
    meta: dict[str, Any] = {**config.to_json(), key: rule, "n_clamped_ends": counts[0]}
    meta |= {"n_dropped_windows": counts[1]} if config.setting == SCHEMA else {}
    meta = {k: str(v) for k, v in meta.items() if k != "frames"}
    table, drops = _windows_table(videos, windows), _drops_table(videos, windows)
    result = _result(videos, table, drops, names, *counts, up_to_date=False)
    return PlannedWindows(config, record, result, {names[0]: table, names[1]: drops}, meta)


def write_windows(store: Store, plan: PlannedWindows) -> WindowsResult:
    """Write a planned run's tables and commit its stage (nothing to do when up to date)."""
    if plan.result.up_to_date:
        return plan.result
    ds, stage = plan.config.dataset, plan.config.stage
    with store.writing(ds, stage):
        store.uncommit(ds, stage)
        store.write_tables(
            ds, plan.tables, extra_metadata=dict.fromkeys(plan.tables, plan.metadata)
        )
        store.commit(ds, replace(plan.record, report=_report(plan.result)))
    return plan.result


def _stage_record(store: Store, config: WindowsConfig) -> StageRecord:
    ingest = store.stage_digest(config.dataset, stages.INGEST)
    if ingest is None:
        raise StoreError(
            store.path(config.dataset), "dataset not ingested: run `clad-data ingest` first"
        )
    inputs = {}
    if config.frames is not None:
        if not config.frames.is_file():
            raise InputError(config.frames, "no such frames file", "--frames")
        inputs = {
            f"frames:{k}": v for k, v in hash_files([config.frames], config.frames.parent).items()
        }
        # Upstream even with --frames: the features stage may rewrite the steps table (NIV).
        features = store.stage_digest(config.dataset, stages.FEATURES)
    else:  # the lengths come from the features stage: it must be of this ingest
        features = store.require_fresh(
            config.dataset, stages.FEATURES, "clad-data features import (or pass --frames FILE)"
        )
    return StageRecord(
        config.stage,
        inputs=inputs,
        params=config.to_json(),
        upstream={stages.INGEST: ingest, stages.FEATURES: features},
        outputs=config.tables,
    )


def drop_rule(store: Store, dataset: str) -> str:
    """The dataset's video drop rule, from the videos table's metadata."""
    rule = store.table_metadata(dataset, "videos").get(DROP_RULE_KEY)
    path = store.table_path(dataset, "videos")
    if rule is None:
        raise SchemaError(path, "no drop rule in the table metadata", f"clad.{DROP_RULE_KEY}")
    if rule not in DROP_RULES:
        raise SchemaError(path, f"unknown drop rule {rule!r}", f"clad.{DROP_RULE_KEY}")
    return rule


def schema_rounding(store: Store, dataset: str) -> str:
    """How the schema setting rounds this dataset's times, from the videos table's metadata."""
    rounding = store.table_metadata(dataset, "videos").get(SCHEMA_ROUNDING_KEY)
    path, field = store.table_path(dataset, "videos"), f"clad.{SCHEMA_ROUNDING_KEY}"
    if rounding is None:
        raise SchemaError(
            path, "no schema rounding in the metadata: re-run clad-data ingest", field
        )
    if rounding not in ROUNDINGS:
        raise SchemaError(path, f"unknown schema rounding {rounding!r}", field)
    return rounding


def _n_frames(config: WindowsConfig, videos: pa.Table) -> np.ndarray:
    """int64 [V] feature length of every video, 0 where it has no features."""
    if config.frames is not None:
        mapping = read_frames_file(config.frames)
        ids = videos.column("video_id").to_pylist()
        return np.array([mapping.get(v, 0) for v in ids], dtype=np.int64)
    return videos.column("n_frames").fill_null(0).to_numpy().astype(np.int64)


def read_frames_file(path: Path) -> dict[str, int]:
    """Parse a ``--frames`` file: a JSON object mapping video id to a non-negative n_frames."""
    try:
        mapping = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not readable as JSON ({exc})") from exc
    if not isinstance(mapping, dict):
        raise InputError(path, "expected a JSON object {video_id: n_frames}")
    for key, value in mapping.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise InputError(path, f"n_frames must be an integer >= 0, got {value!r}", key)
    return mapping


@dataclass(frozen=True)
class StepLists:
    """Every video's steps in file order, as CSR: video ``v`` owns rows ``offsets[v]:offsets[v+1]``
    (videos in the videos table's order); times in feature frames (``seconds_to_frames``)."""

    offsets: np.ndarray  # int64 [V+1]
    start: np.ndarray  # float64 [S]
    end: np.ndarray  # float64 [S]
    action: np.ndarray  # int [S]


def step_lists(store: Store, dataset: str, videos: pa.Table, steps: pa.Table) -> StepLists:
    """Group the steps table by video in file order; a step of an unknown video is an error."""
    position = pc.index_in(steps.column("video_id"), value_set=videos.column("video_id"))
    if position.null_count:
        unknown = steps.column("video_id").filter(pc.is_null(position))[0].as_py()
        path = store.table_path(dataset, "steps")
        raise SchemaError(path, f"video {unknown!r} is not in the videos table", "video_id")
    position = position.to_numpy()
    order = np.lexsort((steps.column("order").to_numpy(), position))
    counts = np.bincount(position, minlength=videos.num_rows)
    fps = videos.column("fps").to_numpy().astype(np.float64)[position[order]]
    return StepLists(
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        start=seconds_to_frames(steps.column("start_s").to_numpy()[order], fps),
        end=seconds_to_frames(steps.column("end_s").to_numpy()[order], fps),
        action=steps.column("action_index").to_numpy()[order],
    )


def _apply_rules(
    store: Store,
    dataset: str,
    videos: pa.Table,
    steps: pa.Table,
    n_frames: np.ndarray,
    rule: str,
    config: WindowsConfig,
) -> Windows:
    """Group the steps by video in file order (CSR) and run the pure rules (``rule``: the drop
    rule, or for the schema setting its rounding)."""
    lists = step_lists(store, dataset, videos, steps)
    if config.setting == SCHEMA:
        return make_schema_windows(
            lists.offsets, lists.start, lists.end, lists.action, n_frames, rule, config.horizon
        )
    return make_windows(
        lists.offsets,
        lists.start,
        lists.end,
        lists.action,
        n_frames,
        rule,
        config.setting,
        config.horizon,
    )


def seconds_to_frames(seconds: np.ndarray, fps: np.ndarray) -> np.ndarray:
    """Step times in feature-frame units, which the rules floor and ceil.

    An identity at one frame per second (the released S3D features). At other rates (FMB: 10)
    the product is rounded to 1e-6 first, so ``0.7 s x 10`` is frame 7, not 7.000000000000001
    (whose ceiling would be 8).
    """
    return np.where(fps == 1.0, seconds, np.round(seconds * fps, 6))


def _lists(values: np.ndarray) -> pa.ListArray:
    """int32 [W, K] -> list<int32> column of W rows, without the ``NO_FRAME`` slots (the
    schema setting's observations cut by the video's edge)."""
    present = values != NO_FRAME
    offsets = np.concatenate([[0], np.cumsum(present.sum(axis=1))]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values[present], pa.int32()))


def _windows_table(videos: pa.Table, windows: Windows) -> pa.Table:
    take = pa.array(windows.video)
    columns = {
        "window_id": pa.array(np.arange(len(windows.video), dtype=np.int64)),
        "video_id": videos.column("video_id").take(take),
        "split": videos.column("split").take(take),
        "task_index": videos.column("task_index").take(take),
        "actions": _lists(windows.actions),
        "step_start": _lists(windows.step_start),
        "step_end": _lists(windows.step_end),
        "pad": pa.array(windows.pad, pa.int8()),
        "obs_start_frames": _lists(windows.obs_start),
        "obs_goal_frames": _lists(windows.obs_goal),
    }
    return pa.table(columns, schema=WINDOWS)


def _drops_table(videos: pa.Table, windows: Windows) -> pa.Table:
    dropped = np.flatnonzero(windows.drop_reason != KEPT)
    columns = {
        "video_id": videos.column("video_id").take(pa.array(dropped)),
        "split": videos.column("split").take(pa.array(dropped)),
        "reason": pa.array(windows.drop_reason[dropped].tolist(), pa.string()),
    }
    return pa.table(columns, schema=WINDOW_DROPS)


def _result(
    videos: pa.Table,
    windows: pa.Table,
    drops: pa.Table,
    names: tuple[str, str],
    n_clamped: int,
    n_dropped: int,
    up_to_date: bool,
) -> WindowsResult:
    """Summarise per split from the tables: a skipped run reads them, so it reports the same."""
    per_video = _counts(videos.column("split"))
    per_window = _counts(windows.column("split"))
    splits = {}
    for split in (s for s in SPLITS if s in per_video):
        mine = drops.filter(pc.equal(drops.column("split"), split)).column("reason")
        dropped = _counts(mine)
        kept = per_video[split] - sum(dropped.values())
        splits[split] = SplitSummary(per_video[split], kept, per_window.get(split, 0), dropped)
    return WindowsResult(
        names[0], names[1], windows.num_rows, n_clamped, splits, up_to_date, n_dropped
    )


def _report(result: WindowsResult) -> dict[str, Any]:
    """The manifest's record of what the run found."""
    return {
        "n_windows": result.n_windows,
        "n_clamped_ends": result.n_clamped_ends,
        "n_dropped_windows": result.n_dropped_windows,
        "splits": {split: asdict(summary) for split, summary in result.splits.items()},
    }


def _counts(column: pa.ChunkedArray) -> dict[str, int]:
    counts = pc.value_counts(column).to_pylist()
    return {c["values"]: c["counts"] for c in counts}
