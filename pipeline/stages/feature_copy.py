"""The work ``features import`` hands its workers: scan the files, then fill and write shards.

A scan either skims a file (``feature_skim``: its layout, nothing of its frames read) or, when a
committed import must stay intact should a file be bad, reads it once, hashing it (with each
algorithm asked for: ``input_digest``) and checking it whole. A unit's write reads each of its
files once, frames straight into the shard, hashing the file from the same bytes, then writes
the shard with its crc32c. This module imports numpy and
the file readers only, not zarr, pyarrow or the store, so a spawned worker starts quickly.
Details: docs/data.md#features, docs/benchmarks.md#import-speed.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field

import numpy as np

from pipeline.files import input_digest
from pipeline.files.feature_skim import Skim, copy_frames, same_steps, skim
from pipeline.files.safe_load import FRAMES_KEY, FileSteps, load_feature_file
from pipeline.stages import feature_shards
from pipeline.stages.feature_shards import ShardFormat
from schemas import InputError, layout


@dataclass(frozen=True)
class FileScan:
    """What the scan learns of one file (small: travels to and from workers)."""

    n_frames: int
    dim: int
    steps: FileSteps | None
    layout: Skim | None  # where its frames lie; None: the write loads the file whole
    size: int  # bytes, and the time it was last modified: the resume plan's fingerprint
    mtime_ns: int
    # when the scan read the file (a committed import to protect): its digest by algorithm
    digests: dict[input_digest.Kind, str] = field(default_factory=dict)

    def fingerprint(self) -> list[int | None]:
        return [self.size, self.mtime_ns, self.layout.frames_at if self.layout else None]


def scan_batch(
    paths: list[str], kinds: tuple[input_digest.Kind, ...], parsed: dict[int, Skim]
) -> tuple[list[str], list[FileScan]]:
    """``paths`` and each one's ``FileScan``: skimmed (no ``kinds``; ``parsed``: the skims to
    reuse, shared by a scan's threads), or checked whole and hashed with each of ``kinds``."""
    return paths, [_scan(path, kinds, parsed) for path in paths]


def _scan(path: str, kinds: tuple[input_digest.Kind, ...], parsed: dict[int, Skim]) -> FileScan:
    try:
        stat = os.stat(path)
        data = _read(path) if kinds else None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or type(exc).__name__})") from exc
    found = skim(path, data, parsed)
    if found is not None and data is None:
        return FileScan(found.n_frames, found.dim, found.steps, found, found.size, stat.st_mtime_ns)
    loaded = load_feature_file(path, data)  # every check of a whole load, and its errors
    digests = {} if data is None else {kind: input_digest.of_bytes(data, kind) for kind in kinds}
    return FileScan(
        loaded.n_frames, loaded.dim, loaded.steps, found, stat.st_size, stat.st_mtime_ns, digests
    )


def _read(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read()


@dataclass(frozen=True)
class Segment:
    """Rows ``[src_lo, src_hi)`` of file ``path`` go to unit rows starting at ``dst_lo``."""

    path: str
    src_lo: int
    src_hi: int
    dst_lo: int
    scan: FileScan  # the file as the scan found it (a changed file is an error)


@dataclass(frozen=True)
class Unit:
    """One shard of ``features``: rows ``[start, stop)``, written whole by one task."""

    index: int
    start: int
    stop: int
    segments: tuple[Segment, ...]


@dataclass(frozen=True)
class ShardTarget:
    """Where a unit's shard goes: ``root`` is a local directory (``local``) or a store URL."""

    root: str
    local: bool
    dataset: str
    fmt: ShardFormat


@dataclass(frozen=True)
class UnitResult:
    """A written unit: its shard's path in the dataset, its checksum (None: all fill, nothing
    stored) and the digest of each file it read (``input_digest.CURRENT``)."""

    index: int
    shard: str
    checksum: str | None
    inputs: dict[str, str]


def write_unit(unit: Unit, target: ShardTarget) -> UnitResult:
    """Fill the unit's shard from its files, one read each, and store it (runs on a worker)."""
    fmt = target.fmt
    room = fmt.buffer(unit.stop - unit.start, _backing(fmt.shard_bytes))
    rows = fmt.rows(room)
    inputs = {}
    for seg in unit.segments:
        inputs[seg.path] = _copy(seg, rows[seg.dst_lo : seg.dst_lo + seg.src_hi - seg.src_lo])
    shard, key = fmt.encode(room), f"{layout.FEATURES}/{fmt.key(unit.index)}"
    if target.local:
        feature_shards.write_file(os.path.join(target.root, target.dataset, key), shard)
    else:
        from pipeline.store import Store  # an object store: zarr's own writer

        feature_shards.write(Store(target.root).zarr_store(), f"{target.dataset}/{key}", shard)
    checksum = None if shard is None else feature_shards.checksum(shard)
    return UnitResult(unit.index, key, checksum, inputs)


_worker = threading.local()  # per worker thread (or process): its shard buffer


def _backing(size: int) -> np.ndarray:
    """A shard-sized buffer this thread reuses for every unit it writes: a fresh 32 MiB buffer
    per shard costs its page faults and the kernel's zeroing again (0.2-0.4 CPU s per 1.7 GB);
    the shard is written out before ``write_unit`` returns, so the next unit may refill it."""
    backing = getattr(_worker, "backing", None)
    if backing is None or backing.size != size:
        backing = _worker.backing = np.empty(size, np.uint8)
    return backing


def _copy(seg: Segment, out: np.ndarray) -> str:
    """Rows ``[src_lo, src_hi)`` of ``seg``'s file into ``out``; the digest of the whole file."""
    scan = seg.scan
    try:
        if scan.layout is not None:
            return copy_frames(seg.path, scan.layout, out, seg.src_lo)
        data = _read(seg.path)
    except OSError as exc:
        raise InputError(seg.path, f"cannot read ({exc.strerror or type(exc).__name__})") from exc
    loaded = load_feature_file(seg.path, data)
    if (loaded.n_frames, loaded.dim) != (scan.n_frames, scan.dim) or not same_steps(
        loaded.steps, scan.steps
    ):
        raise InputError(seg.path, "changed during import: run it again", FRAMES_KEY)
    out[:] = loaded.frames[seg.src_lo : seg.src_hi]
    return input_digest.of_bytes(data)
