"""The second half of ``features import``: one unit per shard (no two writers share one), written.

Each unit written is recorded in the array's ``clad.import`` attribute, so that a re-run after
``kill -9`` writes only what is missing; the marker is removed at the commit. A unit's write reads
each of its files once, into its shard, hashing it from the same bytes (``feature_copy``,
``input_digest``). Details: docs/data.md#features, docs/benchmarks.md#import-speed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NotRequired, TypedDict, cast

import numpy as np
from tqdm import tqdm

from pipeline.distributed import Runner
from pipeline.files import input_digest
from pipeline.stages.feature_config import ImportConfig
from pipeline.stages.feature_copy import FileScan, Segment, ShardTarget, Unit, write_unit
from pipeline.stages.feature_shards import ShardFormat
from pipeline.store import Store, digest_of
from schemas import InputError, layout

if TYPE_CHECKING:
    import zarr

PROGRESS_ATTR = "clad.import"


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
    """What ``write_features`` did: units found done, units written, every shard's checksum,
    the digest of every file read (by path)."""

    resumed: int
    written: int
    checksums: dict[str, str | None]
    inputs: dict[str, str]


@contextlib.contextmanager
def rolled_back(store: Store, dataset: str, run: Runner) -> Iterator[None]:
    """Around ``write_features``: a bad file found meanwhile removes the array (nothing is
    committed, and what a bad file's import wrote is no use to a resume) once running writes
    have ended."""
    try:
        yield
    except InputError:
        run.close()
        group = store.group(dataset)
        if layout.FEATURES in group:
            del group[layout.FEATURES]
        raise


def write_features(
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
    plan = plan_digest(config, files, scans, offsets, dim, upstream)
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


def plan_digest(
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


def drop_marker(store: Store, dataset: str) -> None:
    """Remove the progress marker once every unit is written, before the commit: it is for
    resuming an interrupted import only. Left on a committed one, a re-import of files changed
    in their bytes but not in size or time (found stale by their digests) matched its plan:
    every unit "resumed", so the write's digests were the old ones ("changed during import"),
    and the run after that, skimming an uncommitted import, committed the old bytes."""
    array = store.group(dataset)[layout.FEATURES]
    if PROGRESS_ATTR in array.attrs:
        del array.attrs[PROGRESS_ATTR]
