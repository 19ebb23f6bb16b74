"""``features import``: released per-video feature files -> one concatenated Zarr array.

The run: match, scan, plan (one unit per shard, so no two writers share one), write (each unit
recorded in the array's ``clad.import`` attribute, so a re-run after ``kill -9`` writes only what is
missing; removed at the commit), commit (the manifest entry last), all under the dataset's writer
lock. Each file is read once: the scan only skims it (``feature_skim``: its layout, dim and steps)
and the write reads it into its shard, hashing it from the same bytes (``feature_copy``,
``input_digest``). When an import is committed, the scan reads and checks every file whole first
instead, hashing it also as the committed record did (sha256 before xxh3_128), so an up-to-date
import is a no-op and a bad file leaves the committed one intact; a bad file found while writing a
first import removes what it wrote. Details: docs/data.md#features, docs/benchmarks.md#import-speed.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NotRequired, TypedDict, cast

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from pipeline.distributed import Runner, SchedulerConfig, runner
from pipeline.files import input_digest
from pipeline.files.feature_skim import Skim
from pipeline.files.feature_steps import StepsReport, merge_file_steps
from pipeline.stages.feature_copy import (
    FileScan,
    Segment,
    ShardTarget,
    Unit,
    scan_batch,
    write_unit,
)
from pipeline.stages.feature_shards import ShardFormat
from pipeline.store import StageRecord, Store, digest_of
from schemas import InputError, StoreError, layout, stages

if TYPE_CHECKING:
    import zarr

STAGE = stages.FEATURES
PROGRESS_ATTR = "clad.import"
EXTENSIONS = (".npy", ".npz")


@dataclass(frozen=True)
class ImportConfig:
    """Settings of one ``features import`` run (``params()`` goes into the manifest)."""

    dataset: str
    source: Path  # directory holding <feature_stem>.npy or .npz per video
    dim: int | None = None  # expected feature dim; None: the first file's
    chunk_frames: int = 128  # rows per inner chunk (what one random window read fetches)
    shard_frames: int = 16384  # rows per shard object (32 MiB at D=512); a multiple of the chunk
    files_per_task: int = 64  # files per scan task
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    allow_missing: bool = False  # import although some videos have no file (else an error)
    force: bool = False  # rewrite even when up to date (e.g. after validate found a bad shard)

    def __post_init__(self) -> None:
        if self.chunk_frames < 1 or self.shard_frames % self.chunk_frames:
            raise ValueError(
                f"shard_frames {self.shard_frames} must be a multiple of chunk_frames "
                f"{self.chunk_frames}"
            )

    def params(self) -> dict[str, Any]:
        return {
            "dim": self.dim,
            "chunk_frames": self.chunk_frames,
            "shard_frames": self.shard_frames,
        }


@dataclass(frozen=True)
class ImportResult:
    """What an import did; ``report`` is also stored in the manifest entry."""

    dataset: str
    n_videos: int
    with_features: int
    total_frames: int
    dim: int
    missing: tuple[str, ...]  # video ids without a feature file (empty offset range)
    steps: StepsReport  # steps taken from files, and where they disagree with the csvs
    skipped: bool = False  # the stage was already up to date: nothing written
    resumed_units: int = 0  # shards found complete from an interrupted run
    written_units: int = 0


def import_features(store: Store, config: ImportConfig) -> ImportResult:
    """Import the feature files of ``config.source`` into ``store`` (see the module docstring)."""
    if not config.scheduler.shares_memory and store.fs.protocol in ("memory", ("memory",)):
        raise StoreError(store.url, "an in-memory store needs --scheduler threads", "scheduler")
    dataset = config.dataset
    with store.writing(dataset, STAGE):
        store.require_dataset(dataset)
        videos = store.read_table(dataset, "videos")
        stems = videos.column("feature_stem").to_pylist()
        files = _match_files(Path(config.source), stems, config.allow_missing)
        upstream = _upstream(store, dataset)
        with runner(config.scheduler) as run:
            committed = store.manifest(dataset).get(STAGE)
            # what made the committed digests: a check of being current compares like with like
            recorded = input_digest.recorded_kind(committed and committed.get("inputs"))
            scans = _run_scan(run, files, config, _scan_kinds(committed, recorded, config.force))
            if committed and not config.force:
                record = _record(config, _input_digests(files, scans, kind=recorded), upstream)
                if store.is_current(dataset, record):
                    return _result(dataset, committed["report"], True)
            lengths, dim = _check_lengths(files, scans, config)
            steps = merge_file_steps(store, dataset, videos, files, scans)
            offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            store.uncommit(dataset, STAGE)
            written = _write_or_roll_back(store, config, run, files, scans, offsets, dim, upstream)
        record = _record(config, _input_digests(files, scans, written.inputs), upstream)
        _write_offsets(store, dataset, offsets)
        _rewrite_tables(store, dataset, videos, lengths, steps)
        report = _report(videos, files, offsets, dim, steps.report)
        report["source"] = str(Path(config.source).resolve())  # where from (not in the digest)
        report["allow_missing"] = config.allow_missing
        _drop_marker(store, dataset)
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


def _match_files(source: Path, stems: list[str], allow_missing: bool) -> list[str | None]:
    """Per video row: ``<source>/<stem>.npy`` (or ``.npz``), or None when there is none (an
    error unless ``allow_missing``)."""
    if not source.is_dir():
        raise InputError(source, "not a directory of feature files", "--from")
    listed = _listed_files(source)
    matched: list[str | None] = []
    for stem in stems:
        names = (f"{stem}{ext}" for ext in EXTENSIONS)
        # a name not listed is asked of the filesystem too (a case-insensitive one matches it)
        found = next((n for n in names if n in listed or (source / n).is_file()), None)
        matched.append(None if found is None else str(source / found))
    if not any(matched):
        raise InputError(
            source, "no file matches any video's feature_stem (.npy or .npz)", "--from"
        )
    missing = [stem for stem, path in zip(stems, matched, strict=True) if path is None]
    if missing and not allow_missing:
        raise InputError(
            source,
            f"{len(missing)} of {len(stems)} videos have no feature file, e.g. {missing[0]}.npy: "
            "pass --allow-missing to import the others (the missing are listed in the manifest)",
            "--from",
        )
    return matched


def _listed_files(source: Path) -> set[str]:
    """The names of the files in ``source`` (or links to one) from one listing: a stat of each
    video's two names cost 0.03-0.05 s for CrossTask's 2750, on the import's serial path. Empty
    when the directory cannot be listed (its files may still be opened by name)."""
    try:
        with os.scandir(source) as entries:
            return {entry.name for entry in entries if entry.is_file()}
    except OSError:
        return set()


def _scan_kinds(
    committed: Mapping[str, Any] | None, recorded: input_digest.Kind, force: bool
) -> tuple[input_digest.Kind, ...]:
    """What the scan hashes each file with: nothing with no import committed (it only skims),
    else the current algorithm (the write's digests must agree) and the committed record's."""
    if not committed:
        return ()
    return tuple(dict.fromkeys([input_digest.CURRENT, *([] if force else [recorded])]))


def _input_digests(
    files: list[str | None],
    scans: list[FileScan | None],
    read: Mapping[str, str] | None = None,
    kind: input_digest.Kind = input_digest.CURRENT,
) -> dict[str, str]:
    """``{file name: digest}`` of the matched files: the scan's of ``kind``, or those the write
    ``read`` (of the current kind; they must agree with the scan's where it hashed too: else the
    file changed meanwhile)."""
    digests = {}
    for path, scan in zip(files, scans, strict=True):
        if path is None or scan is None:
            continue
        scanned = scan.digests.get(kind)
        digest = scanned if read is None else read[path]
        if digest is None or (scanned is not None and scanned != digest):
            raise InputError(path, "changed during import: run it again", "frames_features")
        digests[Path(path).name] = digest
    return digests


def _upstream(store: Store, dataset: str) -> dict[str, str]:
    digest = store.stage_digest(dataset, stages.INGEST)
    return {stages.INGEST: digest} if digest else {}


# -- scan ----------------------------------------------------------------------------------
def _run_scan(
    run: Runner,
    files: list[str | None],
    config: ImportConfig,
    kinds: tuple[input_digest.Kind, ...],
) -> list[FileScan | None]:
    """Per video row: the file's ``FileScan`` (read whole and hashed with each of ``kinds``, if
    any), None where there is no file."""
    present = [p for p in files if p is not None]
    size = config.files_per_task
    batches = [present[i : i + size] for i in range(0, len(present), size)]
    by_path: dict[str, FileScan] = {}
    label = "hashing and checking" if kinds else "scanning"
    with tqdm(total=len(present), desc=f"{label} feature files", unit="file", disable=None) as bar:
        # one dict for all threads' tasks (a process's task gets a copy: its own batch's)
        parsed: dict[int, Skim] = {}
        for batch, scans in run.map_unordered(scan_batch, batches, kinds, parsed):
            by_path.update(zip(batch, scans, strict=True))
            bar.update(len(batch))
    return [None if p is None else by_path[p] for p in files]


def _check_lengths(
    files: list[str | None], scans: list[FileScan | None], config: ImportConfig
) -> tuple[np.ndarray, int]:
    """Per-row frame counts (0: no file) and the feature dim all files must share."""
    first_path, first_scan = next(
        (p, s) for p, s in zip(files, scans, strict=True) if p is not None and s is not None
    )
    dim = config.dim or first_scan.dim
    for path, scan in zip(files, scans, strict=True):
        if scan is not None and scan.dim != dim:
            origin = "--dim" if config.dim else f"the first file {Path(first_path).name}"
            raise InputError(
                path, f"feature dim {scan.dim}, expected {dim} ({origin})", "frames_features"
            )
    return np.array([0 if s is None else s.n_frames for s in scans], dtype=np.int64), dim


# -- write ---------------------------------------------------------------------------------
def plan_units(
    files: list[str | None], scans: list[FileScan | None], offsets: np.ndarray, shard_frames: int
) -> list[Unit]:
    """One unit per shard of ``[0, offsets[-1])``, listing the file rows that fall in it."""
    total = int(offsets[-1])
    units = []
    for index, start in enumerate(range(0, total, shard_frames)):
        stop = min(start + shard_frames, total)
        first = int(np.searchsorted(offsets, start, side="right")) - 1
        last = int(np.searchsorted(offsets, stop, side="left"))
        segments = []
        for row in range(first, last):
            lo, hi = max(int(offsets[row]), start), min(int(offsets[row + 1]), stop)
            if hi > lo:
                path, scan = files[row], scans[row]
                assert path is not None and scan is not None  # a row with frames has a file
                base = int(offsets[row])
                segments.append(Segment(path, lo - base, hi - base, lo - start, scan))
        units.append(Unit(index, start, stop, tuple(segments)))
    return units


class Progress(TypedDict):
    """The ``clad.import`` attribute of ``features`` (the progress marker): the plan digest it
    belongs to, the units written, ``{unit: [its shard's path, checksum]}`` and ``{unit: the
    digest of each of its files, in segment order, joined by commas}`` (one JSON string a unit:
    the marker is rewritten after every unit, by zarr's pure-Python indented JSON encoder)."""

    plan: str
    done: list[int]
    checksums: NotRequired[dict[str, list[str | None]]]
    inputs: NotRequired[dict[str, str]]


@dataclass(frozen=True)
class Written:
    """What ``_write_features`` did: units found done, units written, every shard's checksum,
    the digest of every file read (by path)."""

    resumed: int
    written: int
    checksums: dict[str, str | None]
    inputs: dict[str, str]


def _write_or_roll_back(
    store: Store,
    config: ImportConfig,
    run: Runner,
    files: list[str | None],
    scans: list[FileScan | None],
    offsets: np.ndarray,
    dim: int,
    upstream: dict[str, str],
) -> Written:
    """``_write_features``; a bad file found meanwhile removes the array (nothing is committed,
    and what a bad file's import wrote is no use to a resume) once running writes have ended."""
    try:
        return _write_features(store, config, run, files, scans, offsets, dim, upstream)
    except InputError:
        run.close()
        group = store.group(config.dataset)
        if layout.FEATURES in group:
            del group[layout.FEATURES]
        raise


def _write_features(
    store: Store,
    config: ImportConfig,
    run: Runner,
    files: list[str | None],
    scans: list[FileScan | None],
    offsets: np.ndarray,
    dim: int,
    upstream: dict[str, str],
) -> Written:
    """Write every unit not already recorded as done (the record keeps their checksums)."""
    units = plan_units(files, scans, offsets, config.shard_frames)
    plan = _plan_digest(config, files, scans, offsets, dim, upstream)
    array = _open_or_create(store, config, (int(offsets[-1]), dim), plan)
    fmt = ShardFormat.of(array)
    # written by _open_or_create and below; Zarr types attributes as any JSON
    marker = cast(Progress, array.attrs[PROGRESS_ATTR])
    done, checksums = set(marker["done"]), dict(marker.get("checksums", {}))
    inputs = dict(marker.get("inputs", {}))
    todo = [u for u in units if not _recorded(u, checksums, inputs)]
    done -= {u.index for u in todo}
    target = ShardTarget(store.root if store.local else store.url, store.local, config.dataset, fmt)
    segments = {u.index: u.segments for u in units}
    with tqdm(total=len(units), initial=len(done), desc="writing shards", disable=None) as bar:
        for result in run.map_unordered(write_unit, todo, target):
            done.add(result.index)
            checksums[str(result.index)] = [result.shard, result.checksum]
            inputs[str(result.index)] = ",".join(
                result.inputs[s.path] for s in segments[result.index]
            )
            progress = Progress(plan=plan, done=sorted(done), checksums=checksums, inputs=inputs)
            array.update_attributes({PROGRESS_ATTR: cast(dict, progress)})
            bar.update(1)
    by_shard: dict[str, str | None] = {}
    for shard, checksum in sorted(checksums.values()):  # [shard path, checksum]
        assert shard is not None  # write_unit's path (only the checksum may be None)
        by_shard[shard] = checksum
    return Written(len(units) - len(todo), len(todo), by_shard, _agreed(units, inputs))


def _recorded(unit: Unit, checksums: Mapping[str, Any], inputs: Mapping[str, Any]) -> bool:
    """The marker records ``unit`` whole: its shard and a digest per file (else it is written
    again, as a unit not recorded is)."""
    record = inputs.get(str(unit.index))
    return (
        str(unit.index) in checksums
        and isinstance(record, str)
        and record.count(",") == len(unit.segments) - 1
    )


def _agreed(units: list[Unit], inputs: Mapping[str, str]) -> dict[str, str]:
    """``{path: digest}`` from the units' records; a file two units read must have hashed the
    same (else it changed between them)."""
    digests: dict[str, str] = {}
    for unit in units:
        record = inputs[str(unit.index)].split(",")
        for seg, digest in zip(unit.segments, record, strict=True):
            if digests.setdefault(seg.path, digest) != digest:
                raise InputError(seg.path, "changed during import: run it again", "frames_features")
    return digests


def _plan_digest(
    config: ImportConfig,
    files: list[str | None],
    scans: list[FileScan | None],
    offsets: np.ndarray,
    dim: int,
    upstream: dict[str, str],
) -> str:
    """What a resumed run must share with the one it resumes: the settings, upstream, offsets,
    each file's size, modification time and layout (the files are hashed as they are written,
    so their digests are not known before) and the digests' algorithm (a marker of sha256
    digests, written before xxh3_128, is not resumed: its units are written again)."""
    fingerprints = [
        [Path(p).name, *s.fingerprint()] if p and s else None
        for p, s in zip(files, scans, strict=True)
    ]
    plan = {
        "params": config.params(),
        "upstream": upstream,
        "files": fingerprints,
        "digest": input_digest.CURRENT,
    }
    return digest_of({**plan, "offsets": offsets.tolist(), "dim": dim})


def _open_or_create(
    store: Store, config: ImportConfig, shape: tuple[int, int], plan: str
) -> zarr.Array:
    """The ``features`` array: the existing one when its progress marker is for this plan."""
    import zarr

    group = store.group(config.dataset)
    existing = None if config.force else group.get(layout.FEATURES)
    if isinstance(existing, zarr.Array):
        marker = existing.attrs.get(PROGRESS_ATTR)
        if isinstance(marker, Mapping) and marker.get("plan") == plan and existing.shape == shape:
            return existing
    array = group.create_array(
        layout.FEATURES,
        shape=shape,
        chunks=(config.chunk_frames, shape[1]),
        shards=(config.shard_frames, shape[1]),
        dtype="float32",
        compressors=None,  # docs/design.md §8: compression saves 6-8 % and slows random reads ~25 %
        fill_value=0.0,
        overwrite=True,
    )
    array.update_attributes({PROGRESS_ATTR: {"plan": plan, "done": []}})
    return array


def _write_offsets(store: Store, dataset: str, offsets: np.ndarray) -> None:
    group = store.group(dataset)
    array = group.create_array(
        layout.OFFSETS, shape=offsets.shape, chunks=offsets.shape, dtype="int64", overwrite=True
    )
    array[:] = offsets


# -- commit --------------------------------------------------------------------------------
def _drop_marker(store: Store, dataset: str) -> None:
    """Remove the progress marker once every unit is written, before the commit: it is for
    resuming an interrupted import only. Left on a committed one, a re-import of files changed
    in their bytes but not in size or time (found stale by their digests) matched its plan:
    every unit "resumed", so the write's digests were the old ones ("changed during import"),
    and the run after that, skimming an uncommitted import, committed the old bytes."""
    array = store.group(dataset)[layout.FEATURES]
    if PROGRESS_ATTR in array.attrs:
        del array.attrs[PROGRESS_ATTR]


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
