"""``validate_store``: check a whole store against ``schemas`` and report every problem found.

First, a local dataset holding anything but regular files and directories (a FIFO, a device,
a link) is reported and nothing of it opened. Then tables against their contracts and each
other, arrays against their tables (the window arrays as every reader checks them:
``schemas.windows``), the manifest's commits, upstream digests and recorded outputs, and
(unless ``quick``) every checksum the manifest records. Details: docs/data.md#validate-and-info.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.store import Store, checksum_kind
from schemas import CladDataError, layout
from schemas.objects import special_entries
from schemas.stages import (
    FEATURES,
    INGEST,
    MATERIALISE,
    STATES,
    TEXT,
    TRANSITIONS,
    WINDOWS,
    split_stage,
    stage_name,
    text_stage,
)
from schemas.tables import BASE_TABLES
from schemas.validate import (
    check_dense_index,
    check_references,
    check_transitions,
    validate_table,
)
from schemas.windows import open_windows

WINDOWS_RE = re.compile(r"^windows_(?P<name>[a-z]+_T(?P<T>\d+))$")
WINDOW_TABLE_RE = re.compile(r"^windows_(?P<name>[a-z]+_T\d+)(_drops)?$")
FRAME_COLUMNS = ("step_start", "step_end", "obs_start_frames", "obs_goal_frames")
Manifest = Mapping[str, Mapping[str, Any]]  # stage -> record, as ``Store.manifest`` reads it


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a store: where, which field, what."""

    path: str
    problem: str
    field: str | None = None

    def __str__(self) -> str:
        return f"{self.path}" + (f" [{self.field}]" if self.field else "") + f": {self.problem}"


def validate_store(
    store: Store, datasets: list[str] | None = None, quick: bool = False
) -> list[Problem]:
    """Every problem in ``store`` (empty: the store is consistent); ``quick`` skips checksums."""
    names = datasets if datasets is not None else store.datasets()
    if not names:
        return [Problem(store.url, "no datasets (no manifest.json under the store root)")]
    problems = []
    for dataset in names:
        if not store.fs.exists(store.path(dataset, layout.MANIFEST)):
            present = ", ".join(store.datasets()) or "none"
            problems.append(Problem(store.path(dataset), f"no such dataset (present: {present})"))
            continue
        problems.extend(_dataset_problems(store, dataset, quick))
    return problems


def _dataset_problems(store: Store, dataset: str, quick: bool) -> Iterator[Problem]:
    if store.local:  # a FIFO would block the first read of it, a link lead out: open nothing
        special = [Problem(path, problem) for path, problem in special_entries(store.path(dataset))]
        if special:
            yield from special
            return
    tables = yield from _read_tables(store, dataset)
    yield from _check(lambda: _check_indices(store, dataset, tables))
    yield from _check_window_frames(store, dataset, tables)
    try:
        committed = store.manifest(dataset)  # read once: the checks below all need it
    except CladDataError as exc:
        yield Problem(exc.path, exc.problem, exc.field)
        return
    yield from _check_committed_tables(store, dataset, tables, committed)
    yield from _check_arrays(store, dataset, tables, committed)
    yield from _check_manifest(store, dataset, committed)
    yield from _check_outputs(store, dataset, committed)
    if not quick:
        yield from _check_checksums(store, dataset, committed)


def _check(func) -> Iterator[Problem]:
    """Run a check that raises ``CladDataError``s; yield what it raised or returned."""
    try:
        yield from func() or ()
    except CladDataError as exc:
        yield Problem(exc.path, exc.problem, exc.field)


def _read_tables(store: Store, dataset: str):
    """Read and validate every table; yields problems, returns the tables that passed."""
    names = store.tables(dataset)
    for missing in sorted(set(BASE_TABLES) - set(names)):
        yield Problem(store.table_path(dataset, missing), "missing table")
    tables: dict[str, pa.Table] = {}
    for name in names:
        path = store.table_path(dataset, name)
        try:
            table = store.read_table(dataset, name, validate=False)
            validate_table(table, name, path, dataset)
        except KeyError:
            yield Problem(path, "a table the contract does not know")
            continue
        except CladDataError as exc:
            yield Problem(exc.path, exc.problem, exc.field)
            continue
        tables[name] = table
    return tables


def _check_indices(store: Store, dataset: str, tables: dict[str, pa.Table]) -> list[Problem]:
    """Dense indices and references between tables (only for the tables that are present)."""
    path = lambda name: store.table_path(dataset, name)  # noqa: E731
    n_tasks = n_actions = None
    problems = []
    for name, column in (("tasks", "task_index"), ("actions", "action_index")):
        if name in tables:
            try:
                n = check_dense_index(tables[name], column, path(name))
            except CladDataError as exc:
                problems.append(Problem(exc.path, exc.problem, exc.field))
                continue
            n_tasks, n_actions = (n, n_actions) if name == "tasks" else (n_tasks, n)
    video_ids = set(tables["videos"].column("video_id").to_pylist()) if "videos" in tables else None
    if video_ids is not None and len(video_ids) != tables["videos"].num_rows:
        problems.append(Problem(path("videos"), "duplicate video ids", "video_id"))
    for name, table in tables.items():
        problems.extend(_references(path(name), table, n_tasks, n_actions, video_ids))
    if "transitions" in tables and n_actions is not None:
        try:  # ids in the vocabulary, counts >= 1: what every reader of the table checks
            check_transitions(tables["transitions"], n_actions, path("transitions"))
        except CladDataError as exc:
            problems.append(Problem(exc.path, exc.problem, exc.field))
    return problems


def _references(path: str, table: pa.Table, n_tasks, n_actions, video_ids) -> Iterator[Problem]:
    columns = table.schema.names
    checks = [("task_index", n_tasks), ("action_index", n_actions)]
    if "actions" in columns:
        checks.append(("actions", n_actions))
    for column, n in checks:
        if column in columns and n is not None:
            yield from _check(lambda c=column, n=n: check_references(table.column(c), n, path, c))
    if video_ids is not None and "video_id" in columns and not path.endswith("videos.parquet"):
        unknown = set(table.column("video_id").to_pylist()) - video_ids
        if unknown:
            yield Problem(
                path, f"{len(unknown)} unknown videos, e.g. {sorted(unknown)[0]!r}", "video_id"
            )


def _uncommitted(path: str, command: str) -> Problem:
    return Problem(
        path,
        f"present but not committed in the manifest (an interrupted run?): re-run {command}",
    )


def _check_committed_tables(
    store: Store, dataset: str, tables: dict[str, pa.Table], committed: Manifest
) -> Iterator[Problem]:
    """Every table belongs to a committed stage (a crash mid-stage leaves it uncommitted)."""
    for name in sorted(tables):
        match = WINDOW_TABLE_RE.match(name)
        stage = stage_name(WINDOWS, match["name"]) if match else INGEST
        if stage not in committed:
            command = "clad-data windows" if match else "clad-data ingest"
            yield _uncommitted(store.table_path(dataset, name), command)


def _check_window_frames(
    store: Store, dataset: str, tables: dict[str, pa.Table]
) -> Iterator[Problem]:
    """Every frame index of a window lies in [0, n_frames) of its video (when n_frames is known)."""
    if "videos" not in tables:
        return
    videos = tables["videos"]
    for name in sorted(n for n in tables if WINDOWS_RE.match(n)):
        windows = tables[name]
        row = pc.index_in(windows.column("video_id"), value_set=videos.column("video_id"))
        known = pc.fill_null(row, -1).to_numpy(zero_copy_only=False)
        n_frames = videos.column("n_frames").to_numpy(zero_copy_only=False)
        for column in FRAME_COLUMNS:
            lists = windows.column(column).combine_chunks()
            frames = pc.list_flatten(lists).to_numpy(zero_copy_only=False)
            owner = known[pc.list_parent_indices(lists).to_numpy()]
            limit = np.where(owner >= 0, n_frames[np.maximum(owner, 0)], np.nan)
            bad = np.flatnonzero((frames < 0) | (frames >= limit))  # NaN limits never fail
            if len(bad):
                w = int(pc.list_parent_indices(lists).to_numpy()[bad[0]])
                yield Problem(
                    store.table_path(dataset, name),
                    f"{len(bad)} frame indices outside [0, n_frames), e.g. window "
                    f"{windows.column('window_id')[w].as_py()}: frame {int(frames[bad[0]])} of a "
                    f"{int(limit[bad[0]])}-frame video",
                    column,
                )


def _check_arrays(
    store: Store, dataset: str, tables: dict[str, pa.Table], committed: Manifest
) -> Iterator[Problem]:
    try:
        group = store.group(dataset, mode="r")
    except (CladDataError, FileNotFoundError):  # zarr's GroupNotFoundError is one
        return  # no arrays yet (tables only, before features import): nothing to check
    if layout.FEATURES in group or layout.OFFSETS in group:
        if FEATURES not in committed:
            yield Problem(
                store.path(dataset, layout.FEATURES),
                "present but not committed in the "
                "manifest (an interrupted import?): re-run features import",
            )
        yield from _check_offsets(store, dataset, group, tables.get("videos"))
    yield from _check_windows(store, dataset, group, tables, committed)
    yield from _check_text(store, dataset, group, tables.get("actions"), committed)


def _check_offsets(store: Store, dataset: str, group, videos: pa.Table | None) -> Iterator[Problem]:
    where = store.path(dataset, layout.OFFSETS)
    if layout.FEATURES not in group or layout.OFFSETS not in group:
        yield Problem(
            store.path(dataset), "features and offsets must both be present", layout.OFFSETS
        )
        return
    features, offsets_array = group[layout.FEATURES], group[layout.OFFSETS]
    if videos is not None and offsets_array.shape[0] > videos.num_rows + 1:
        # not read: zarr.json may claim any length, and reading would allocate all of it
        found, expected = offsets_array.shape[0], videos.num_rows
        yield Problem(where, f"{found} offsets for {expected} videos (expected V + 1)")
        return
    offsets = offsets_array[:]
    if features.ndim != 2 or features.dtype != np.float32:
        yield Problem(
            store.path(dataset, layout.FEATURES),
            f"{features.dtype} {features.shape}, expected float32 [frames, D]",
        )
    if offsets.ndim != 1 or len(offsets) == 0 or offsets[0] != 0 or np.any(np.diff(offsets) < 0):
        yield Problem(where, "offsets must start at 0 and never decrease")
        return
    if offsets[-1] != features.shape[0]:
        yield Problem(where, f"last offset {offsets[-1]}, features has {features.shape[0]} rows")
    if videos is None:
        return
    if len(offsets) != videos.num_rows + 1:
        yield Problem(
            where, f"{len(offsets)} offsets for {videos.num_rows} videos (expected V + 1)"
        )
        return
    lengths = np.diff(offsets)
    n_frames = np.array([n or 0 for n in videos.column("n_frames").to_pylist()])
    bad = np.flatnonzero(n_frames != lengths)
    if len(bad):
        vid = videos.column("video_id")[int(bad[0])].as_py()
        yield Problem(
            store.table_path(dataset, "videos"),
            f"{len(bad)} videos whose n_frames differ from the offsets, e.g. {vid!r}: "
            f"{n_frames[bad[0]]} vs {lengths[bad[0]]}",
            "n_frames",
        )


def _check_windows(
    store: Store, dataset: str, group, tables: dict[str, pa.Table], committed: Manifest
) -> Iterator[Problem]:
    if layout.WINDOWS_GROUP not in group:
        return
    for name in sorted(group[layout.WINDOWS_GROUP].group_keys()):
        table_name = f"windows_{name}"
        where = store.path(dataset, layout.WINDOWS_GROUP, name)
        if table_name not in tables:
            yield Problem(where, f"no valid table {table_name!r} for these window arrays")
            continue
        windows = group[layout.WINDOWS_GROUP][name]
        found = [*_check_materialised(store, dataset, name, windows, committed)]
        found += _check_window_rows(where, windows, tables[table_name].num_rows, table_name)
        yield from found
        if not found and "tasks" in tables and "actions" in tables:
            vocabulary = (tables["tasks"].num_rows, tables["actions"].num_rows)
            yield from _check_window_values(store, dataset, name, committed, vocabulary)


def _check_window_rows(where: str, windows, rows: int, table_name: str) -> Iterator[Problem]:
    """Every window array is there with the table's rows, and actions are [W, T]."""
    with_text = windows.attrs.get("text_encoder") is not None
    for array in layout.WINDOW_ARRAYS:
        if array == "text" and not with_text and array not in windows:
            continue  # materialised without a text stage: a supported, reported choice
        if array not in windows:
            yield Problem(f"{where}/{array}", "missing window array")
        elif windows[array].shape[0] != rows:
            yield Problem(f"{where}/{array}", f"{windows[array].shape[0]} rows, table has {rows}")
    match = WINDOWS_RE.match(table_name)
    if match and "actions" in windows and windows["actions"].shape[1:] != (int(match["T"]),):
        yield Problem(
            f"{where}/actions", f"shape {windows['actions'].shape}, expected [W, {match['T']}]"
        )


def _check_window_values(
    store: Store, dataset: str, name: str, committed: Manifest, vocabulary: tuple[int, int]
) -> Iterator[Problem]:
    """What every reader checks before it trusts the windows (``schemas.windows``): shapes,
    every chunk stored whole, ids in the vocabularies, a finite min-max."""
    setting, _, horizon = name.rpartition("_T")
    record = committed[stage_name(MATERIALISE, name)]
    try:
        open_windows(store, dataset, setting, int(horizon), record, vocabulary)
    except CladDataError as exc:
        yield Problem(exc.path, exc.problem, exc.field)


def _check_materialised(
    store: Store, dataset: str, name: str, windows, committed: Manifest
) -> Iterator[Problem]:
    """Window arrays are those of their committed materialise stage (the digest written last)."""
    where = store.path(dataset, layout.WINDOWS_GROUP, name)
    record = committed.get(stage_name(MATERIALISE, name))
    if record is None:
        yield _uncommitted(where, "clad-data windows")
    elif windows.attrs.get("digest") != record["digest"]:
        yield Problem(where, "arrays do not match their manifest entry: re-run clad-data windows")


def _check_text(
    store: Store, dataset: str, group, actions: pa.Table | None, committed: Manifest
) -> Iterator[Problem]:
    if layout.TEXT_GROUP not in group or actions is None:
        return
    for name in sorted(group[layout.TEXT_GROUP].array_keys()):
        if text_stage(name) not in committed:
            yield _uncommitted(store.path(dataset, layout.text_array(name)), "clad-data text")
        rows = group[layout.TEXT_GROUP][name].shape[0]
        if rows != actions.num_rows:
            yield Problem(
                store.path(dataset, layout.text_array(name)),
                f"{rows} rows for {actions.num_rows} actions",
            )


def _check_manifest(store: Store, dataset: str, stages: Manifest) -> Iterator[Problem]:
    """Stages built from an upstream digest that is no longer the committed one (stale)."""
    where = store.path(dataset, layout.MANIFEST)
    for stage, record in sorted(stages.items()):
        for upstream, digest in sorted(record.get("upstream", {}).items()):
            current = stages.get(upstream, {}).get("digest")
            if current != digest:
                now = f"now {current[:12]}" if current else "no longer committed"
                yield Problem(
                    where,
                    f"stage {stage!r} was built from {upstream} {digest[:12]}, {now}: re-run {stage}",
                    f"stages.{stage}.upstream.{upstream}",
                )


def _check_outputs(store: Store, dataset: str, stages: Manifest) -> Iterator[Problem]:
    """Committed stages whose recorded outputs are not in the store: not to be trusted."""
    for stage, record in sorted(stages.items()):
        for output in store.missing_outputs(dataset, dict(record)):
            yield Problem(
                output,
                f"committed by the {stage} stage, but missing: re-run {_command(stage)}",
                f"stages.{stage}.outputs",
            )


def _check_checksums(store: Store, dataset: str, stages: Manifest) -> Iterator[Problem]:
    """Each stored object is what its stage wrote (a truncated or altered file differs)."""
    for stage, record in sorted(stages.items()):
        for path, expected in sorted(record.get("checksums", {}).items()):
            try:
                found = store.checksum(dataset, path, checksum_kind(expected))
            except OSError as exc:
                yield Problem(store.path(dataset, path), f"unreadable ({exc})")
                continue
            if found != expected:
                what = "missing" if found is None else "truncated or altered"
                yield Problem(
                    store.path(dataset, path),
                    f"{what}: its checksum differs from the manifest's; re-run {_rerun(stage)}",
                    f"stages.{stage}.checksums",
                )


_COMMANDS = {  # the command that rewrites a stage's outputs, by the stage's kind
    INGEST: "clad-data ingest",
    FEATURES: "clad-data features import --force (or features encode)",
    TEXT: "clad-data text",
    WINDOWS: "clad-data windows --force",
    MATERIALISE: "clad-data windows --force",
    TRANSITIONS: "clad-data transitions",
    STATES: "clad-data states",
}


def _command(stage: str) -> str:
    return _COMMANDS.get(split_stage(stage)[0], f"the {stage} stage")


def _rerun(stage: str) -> str:
    if split_stage(stage)[0] == MATERIALISE:
        return "clad-data windows --force"
    return "clad-data features import --force (or features encode)"
