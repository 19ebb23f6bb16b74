"""The first half of ``features import``: match each video to its file, then scan the files.

The scan only skims a file (``feature_skim``: its layout, dim and steps) unless an import is
committed: then it reads and checks every file whole, hashing it also as the committed record did
(sha256 before xxh3_128), so that an up-to-date import is a no-op and a bad file leaves the
committed one intact. Details: docs/data.md#features, docs/benchmarks.md#import-speed.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.distributed import Runner
from pipeline.files import input_digest
from pipeline.files.feature_skim import Skim
from pipeline.stages.feature_config import ImportConfig
from pipeline.stages.feature_copy import FileScan, scan_batch
from schemas import InputError

EXTENSIONS = (".npy", ".npz")


def match_files(source: Path, stems: list[str], allow_missing: bool) -> list[str | None]:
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


def scan_kinds(
    committed: Mapping[str, Any] | None, recorded: input_digest.Kind, force: bool
) -> tuple[input_digest.Kind, ...]:
    """What the scan hashes each file with: nothing with no import committed (it only skims),
    else the current algorithm (the write's digests must agree) and the committed record's."""
    if not committed:
        return ()
    return tuple(dict.fromkeys([input_digest.CURRENT, *([] if force else [recorded])]))


def input_digests(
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


def run_scan(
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


def check_lengths(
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
