"""``features import``: released per-video feature files -> one concatenated Zarr array.

The run: match and scan the files (``feature_scan``), plan one unit per shard and write them,
resumably (``feature_units``), then commit (the manifest entry last), all under the dataset's
writer lock. When an import is committed the scan reads and checks every file whole first, so an
up-to-date import is a no-op and a bad file leaves the committed one intact; a bad file found while
writing a first import removes what it wrote. Details: docs/data.md#features.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.distributed import runner
from pipeline.files import input_digest
from pipeline.files.feature_steps import StepsReport, merge_file_steps
from pipeline.stages.feature_config import ImportConfig, ImportResult
from pipeline.stages.feature_scan import (
    check_lengths,
    input_digests,
    match_files,
    run_scan,
    scan_kinds,
)
from pipeline.stages.feature_units import drop_marker, rolled_back, write_features
from pipeline.store import StageRecord, Store
from schemas import StoreError, layout, stages

STAGE = stages.FEATURES


def import_features(store: Store, config: ImportConfig) -> ImportResult:
    """Import the feature files of ``config.source`` into ``store`` (see the module docstring)."""
    if not config.scheduler.shares_memory and store.fs.protocol in ("memory", ("memory",)):
        raise StoreError(store.url, "an in-memory store needs --scheduler threads", "scheduler")
    dataset = config.dataset
    with store.writing(dataset, STAGE):
        store.require_dataset(dataset)
        videos = store.read_table(dataset, "videos")
        stems = videos.column("feature_stem").to_pylist()
        files = match_files(Path(config.source), stems, config.allow_missing)
        upstream = _upstream(store, dataset)
        with runner(config.scheduler) as run:
            committed = store.manifest(dataset).get(STAGE)
            # what made the committed digests: a check of being current compares like with like
            recorded = input_digest.recorded_kind(committed and committed.get("inputs"))
            scans = run_scan(run, files, config, scan_kinds(committed, recorded, config.force))
            if committed and not config.force:
                record = _record(config, input_digests(files, scans, kind=recorded), upstream)
                if store.is_current(dataset, record):
                    return _result(dataset, committed["report"], True)
            lengths, dim = check_lengths(files, scans, config)
            steps = merge_file_steps(store, dataset, videos, files, scans)
            offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            store.uncommit(dataset, STAGE)
            with rolled_back(store, dataset, run):
                written = write_features(store, config, run, files, scans, offsets, dim, upstream)
        record = _record(config, input_digests(files, scans, written.inputs), upstream)
        _write_offsets(store, dataset, offsets)
        _rewrite_tables(store, dataset, videos, lengths, steps)
        report = _report(videos, files, offsets, dim, steps.report)
        report["source"] = str(Path(config.source).resolve())  # where from (not in the digest)
        report["allow_missing"] = config.allow_missing
        drop_marker(store, dataset)
        store.commit(dataset, replace(record, report=report, checksums=written.checksums))
    return _result(dataset, report, False, written.resumed, written.written)


def _record(config: ImportConfig, inputs: dict[str, str], upstream: dict[str, str]) -> StageRecord:
    return StageRecord(
        STAGE,
        inputs=inputs,
        params=config.params(),
        upstream=upstream,
        outputs=(layout.FEATURES, layout.OFFSETS, "videos", "steps"),
    )


def _upstream(store: Store, dataset: str) -> dict[str, str]:
    digest = store.stage_digest(dataset, stages.INGEST)
    return {stages.INGEST: digest} if digest else {}


# -- commit --------------------------------------------------------------------------------
def _write_offsets(store: Store, dataset: str, offsets: np.ndarray) -> None:
    group = store.group(dataset)
    array = group.create_array(
        layout.OFFSETS, shape=offsets.shape, chunks=offsets.shape, dtype="int64", overwrite=True
    )
    array[:] = offsets


def _rewrite_tables(
    store: Store, dataset: str, videos: pa.Table, lengths: np.ndarray, steps
) -> None:
    """videos.n_frames from the files (null: no file); steps from the files where they carry them."""
    n_frames = pa.array([int(n) if n else None for n in lengths], pa.int32())
    videos = videos.set_column(videos.schema.get_field_index("n_frames"), "n_frames", n_frames)
    tables = {"videos": videos}
    if steps.table is not None:
        tables["steps"] = steps.table
    extra = {name: _own_metadata(store, dataset, name) for name in tables}
    store.write_tables(dataset, tables, extra_metadata=extra)


def _own_metadata(store: Store, dataset: str, table: str) -> dict[str, str]:
    """A table's ``clad.*`` metadata other than what ``write_tables`` sets itself."""
    meta = store.table_metadata(dataset, table)
    return {k: v for k, v in meta.items() if k not in ("dataset", "schema_version")}


def _report(videos: pa.Table, files, offsets: np.ndarray, dim: int, steps: StepsReport) -> dict:
    ids = videos.column("video_id").to_pylist()
    return {
        "n_videos": len(ids),
        "with_features": sum(p is not None for p in files),
        "total_frames": int(offsets[-1]),
        "dim": dim,
        "missing": [v for v, p in zip(ids, files, strict=True) if p is None],
        "n_missing": sum(p is None for p in files),
        "steps": steps.to_json(),
        "hash": f"{input_digest.CURRENT} of each whole file",
    }


def _result(
    dataset: str, report: dict, skipped: bool, resumed: int = 0, written: int = 0
) -> ImportResult:
    return ImportResult(
        dataset=dataset,
        n_videos=report["n_videos"],
        with_features=report["with_features"],
        total_frames=report["total_frames"],
        dim=report["dim"],
        missing=tuple(report["missing"]),
        steps=StepsReport.from_json(report["steps"]),
        skipped=skipped,
        resumed_units=resumed,
        written_units=written,
    )
