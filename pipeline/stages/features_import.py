"""``features import``: released per-video feature files -> one concatenated Zarr array.

The run: match, scan (hash, and check every file before anything is written), plan (one unit per
shard, so no two writers share one), write (each unit recorded in the array's ``clad.import``
attribute, so a re-run after ``kill -9`` writes only what is missing), commit (the manifest entry
last), all under the dataset's writer lock. Details: docs/data.md#features.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NotRequired, TypedDict, cast

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from pipeline.distributed import Runner, SchedulerConfig, runner
from pipeline.files.feature_steps import StepsReport, merge_file_steps
from pipeline.files.safe_load import FileSteps, load_feature_file
from pipeline.stages import feature_shards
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


@dataclass(frozen=True)
class Segment:
    """Rows ``[src_lo, src_hi)`` of file ``path`` go to unit rows starting at ``dst_lo``."""

    path: str
    src_lo: int
    src_hi: int
    dst_lo: int
    n_frames: int  # the file's length at scan time (a changed file is an error)


@dataclass(frozen=True)
class Unit:
    """One shard of ``features``: rows ``[start, stop)``, written whole by one task."""

    index: int
    start: int
    stop: int
    segments: tuple[Segment, ...]


def import_features(store: Store, config: ImportConfig) -> ImportResult:
    """Import the feature files of ``config.source`` into ``store`` (see the module docstring)."""
    if not config.scheduler.shares_memory and store.fs.protocol in ("memory", ("memory",)):
        raise StoreError(store.url, "an in-memory store needs --scheduler threads", "scheduler")
    with store.writing(config.dataset, STAGE):
        store.require_dataset(config.dataset)
        videos = store.read_table(config.dataset, "videos")
        stems = videos.column("feature_stem").to_pylist()
        files = _match_files(Path(config.source), stems, config.allow_missing)
        with runner(config.scheduler) as run:
            # nothing committed to compare with (or --force): hash and check in one pass
            both = config.force or store.stage_digest(config.dataset, STAGE) is None
            scans = _run_scan(run, files, config, hash_files=True, parse=both)
            record = StageRecord(
                STAGE,
                inputs=_input_digests(files, scans),
                params=config.params(),
                upstream=_upstream(store, config.dataset),
                outputs=(layout.FEATURES, layout.OFFSETS, "videos", "steps"),
            )
            if not config.force and store.is_current(config.dataset, record):
                report = store.manifest(config.dataset)[STAGE]["report"]
                return _result(config.dataset, report, True)
            if not both:
                scans = _run_scan(run, files, config, hash_files=False, parse=True)
            lengths, dim = _check_lengths(files, scans, config)
            steps = merge_file_steps(store, config.dataset, videos, files, scans)
            offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            store.uncommit(config.dataset, STAGE)
            written = _write_features(store, config, run, files, offsets, dim, record)
        _write_offsets(store, config.dataset, offsets)
        _rewrite_tables(store, config.dataset, videos, lengths, steps)
        report = _report(videos, files, offsets, dim, steps.report)
        report["source"] = str(Path(config.source).resolve())  # where from (not in the digest)
        report["allow_missing"] = config.allow_missing
        record = replace(record, report=report, checksums=written.checksums)
        store.commit(config.dataset, record)
    return _result(config.dataset, report, False, written.resumed, written.written)


def _match_files(source: Path, stems: list[str], allow_missing: bool) -> list[str | None]:
    """Per video row: ``<source>/<stem>.npy`` (or ``.npz``), or None when there is none (an
    error unless ``allow_missing``)."""
    if not source.is_dir():
        raise InputError(source, "not a directory of feature files", "--from")
    matched: list[str | None] = []
    for stem in stems:
        found = [
            source / f"{stem}{ext}" for ext in EXTENSIONS if (source / f"{stem}{ext}").is_file()
        ]
        matched.append(str(found[0]) if found else None)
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


def _input_digests(files: list[str | None], scans: list[FileScan | None]) -> dict[str, str]:
    """``{file name: sha256}`` of the matched files (scanned with ``hash_files``)."""
    digests = {}
    for path, scan in zip(files, scans, strict=True):
        if path:
            assert scan is not None and scan.sha256 is not None  # _run_scan(hash_files=True)
            digests[Path(path).name] = scan.sha256
    return digests


def _upstream(store: Store, dataset: str) -> dict[str, str]:
    digest = store.stage_digest(dataset, stages.INGEST)
    return {stages.INGEST: digest} if digest else {}


# -- scan ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class FileScan:
    """What the scan learns of one file (small, travels back from workers)."""

    sha256: str | None = None  # when hashed
    n_frames: int = 0  # the rest when parsed
    dim: int = 0
    steps: FileSteps | None = None


def _scan_batch(paths: list[str], hash_files: bool, parse: bool) -> list[FileScan]:
    """Per file: its sha256 (``hash_files``) and what loading and checking it learns (``parse``)."""
    scans = []
    for path in paths:
        digest = _sha256(path) if hash_files else None
        if not parse:
            scans.append(FileScan(digest))
            continue
        loaded = load_feature_file(path)
        scans.append(FileScan(digest, loaded.n_frames, loaded.dim, loaded.steps))
    return scans


def _sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()  # through a small reused buffer


def _run_scan(
    run: Runner, files: list[str | None], config: ImportConfig, hash_files: bool, parse: bool
) -> list[FileScan | None]:
    """Per video row: the file's ``FileScan``, None where there is no file."""
    present = [p for p in files if p is not None]
    size = config.files_per_task
    batches = [present[i : i + size] for i in range(0, len(present), size)]
    by_path: dict[str, FileScan] = {}
    label = " and ".join(w for w, on in (("hashing", hash_files), ("checking", parse)) if on)
    with tqdm(total=len(present), desc=f"{label} feature files", unit="file", disable=None) as bar:
        for batch, scans in run.map_unordered(_scan_tagged, batches, hash_files, parse):
            by_path.update(zip(batch, scans, strict=True))
            bar.update(len(batch))
    return [None if p is None else by_path[p] for p in files]


def _scan_tagged(
    batch: list[str], hash_files: bool, parse: bool
) -> tuple[list[str], list[FileScan]]:
    return batch, _scan_batch(batch, hash_files, parse)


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
def plan_units(files: list[str | None], offsets: np.ndarray, shard_frames: int) -> list[Unit]:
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
                path = files[row]
                assert path is not None  # a row with frames has a file (no file: 0 frames)
                n = int(offsets[row + 1] - offsets[row])
                base = int(offsets[row])
                segments.append(Segment(path, lo - base, hi - base, lo - start, n))
        units.append(Unit(index, start, stop, tuple(segments)))
    return units


def write_unit(
    unit: Unit, store_url: str, dataset: str, fmt: ShardFormat
) -> tuple[int, str, str | None]:
    """Load the unit's file slices into its shard and write the shard whole (runs on a worker).

    Returns the unit's index, its shard's path in the dataset and the shard's checksum (None:
    every chunk is fill, nothing stored).
    """
    room = fmt.buffer(unit.stop - unit.start)
    rows = fmt.rows(room)
    for seg in unit.segments:
        frames = load_feature_file(seg.path).frames
        if frames.shape[0] != seg.n_frames:
            raise InputError(
                seg.path, f"changed during import: {frames.shape[0]} frames, was {seg.n_frames}"
            )
        rows[seg.dst_lo : seg.dst_lo + seg.src_hi - seg.src_lo] = frames[seg.src_lo : seg.src_hi]
    shard, path = fmt.encode(room), f"{layout.FEATURES}/{fmt.key(unit.index)}"
    feature_shards.write(Store(store_url).zarr_store(), f"{dataset}/{path}", shard)
    return unit.index, path, None if shard is None else feature_shards.checksum(shard)


class Progress(TypedDict):
    """The ``clad.import`` attribute of ``features`` (the progress marker): the plan digest it
    belongs to, the units written and ``{unit: [its shard's path, checksum]}``."""

    plan: str
    done: list[int]
    checksums: NotRequired[dict[str, list[str | None]]]


@dataclass(frozen=True)
class Written:
    """What ``_write_features`` did: units found done, units written, every shard's checksum."""

    resumed: int
    written: int
    checksums: dict[str, str | None]


def _write_features(
    store: Store,
    config: ImportConfig,
    run: Runner,
    files: list[str | None],
    offsets: np.ndarray,
    dim: int,
    record: StageRecord,
) -> Written:
    """Write every unit not already recorded as done (the record keeps their checksums)."""
    units = plan_units(files, offsets, config.shard_frames)
    plan = digest_of({"record": record.digest, "offsets": offsets.tolist(), "dim": dim})
    array = _open_or_create(store, config, (int(offsets[-1]), dim), plan)
    fmt = ShardFormat.of(array)
    # written by _open_or_create and below; Zarr types attributes as any JSON
    marker = cast(Progress, array.attrs[PROGRESS_ATTR])
    done, checksums = set(marker["done"]), dict(marker.get("checksums", {}))
    todo = [u for u in units if u.index not in done or str(u.index) not in checksums]
    url = store.root if store.local else store.url
    with tqdm(total=len(units), initial=len(done), desc="writing shards", disable=None) as bar:
        for index, shard, checksum in run.map_unordered(write_unit, todo, url, config.dataset, fmt):
            done.add(index)
            checksums[str(index)] = [shard, checksum]
            array.update_attributes(
                {PROGRESS_ATTR: {"plan": plan, "done": sorted(done), "checksums": checksums}}
            )
            bar.update(1)
    by_shard: dict[str, str | None] = {}
    for shard, checksum in sorted(checksums.values()):  # [shard path, checksum]
        assert shard is not None  # write_unit's path (only the checksum may be None)
        by_shard[shard] = checksum
    return Written(len(units) - len(todo), len(todo), by_shard)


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
        "hash": "sha256 of each whole file",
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
