"""``input_digest``: how a digest is spelled, and ``features import`` comparing like with like: a
store whose manifest recorded sha256 (before xxh3_128) is neither wrongly stale nor wrongly
fresh, and a changed file is found by its digest even with its size and time kept."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import xxhash
from test_features_import import _CRASHING_RUN  # the import killed after 3 recorded units

from pipeline.distributed import SchedulerConfig
from pipeline.files import input_digest
from pipeline.stages import feature_copy, feature_scan, feature_units, features_import
from pipeline.stages.features_import import ImportConfig, import_features
from pipeline.store import StageRecord, Store
from pipeline.validate import validate_store

LENGTHS = [50, 0, 33, 70, 5, 41]  # video 1 has no file


def _import(store: Store, source: Path, **kw) -> features_import.ImportResult:
    config = ImportConfig(
        "toy", source, chunk_frames=8, shard_frames=32, allow_missing=True,
        scheduler=SchedulerConfig("threads", workers=2), **kw,
    )  # fmt: skip
    return import_features(store, config)


def test_a_digest_is_spelled_with_its_algorithm_and_sha256_bare():
    data = b"frames" * 1000
    ours, before = input_digest.of_bytes(data), input_digest.of_bytes(data, "sha256")
    assert ours == f"xxh3_128:{xxhash.xxh3_128_hexdigest(data)}"
    assert before == hashlib.sha256(data).hexdigest()
    assert (input_digest.kind_of(ours), input_digest.kind_of(before)) == ("xxh3_128", "sha256")
    for other in ("", ours.upper(), ours[:-1], f"md5:{'0' * 32}", before[:-1], f"sha256:{before}"):
        assert input_digest.kind_of(other) is None, other
    assert input_digest.recorded_kind({"a.npy": before, "b.npy": before}) == "sha256"
    for odd in (None, {}, {"a.npy": before, "b.npy": ours}, {"a.npy": 3}, ["a"]):
        assert input_digest.recorded_kind(odd) == "xxh3_128", odd  # compared so: never current


def _as_before(store: Store, source: Path) -> None:
    """Rewrite the committed features record as an import before xxh3_128 wrote it: the sha256
    of each file in bare hex, and the stage digest those inputs make."""
    path = Path(store.path("toy", "manifest.json"))
    body = json.loads(path.read_text())
    entry = body["stages"]["features"]
    entry["inputs"] = {
        name: hashlib.sha256((source / name).read_bytes()).hexdigest() for name in entry["inputs"]
    }
    entry["report"]["hash"] = "sha256 of each whole file"
    record = StageRecord("features", entry["inputs"], entry["params"], entry["upstream"])
    entry["digest"] = record.digest
    path.write_text(json.dumps(body, indent=2))


def _keep_stat(path: Path, write) -> None:
    """``write(path)`` leaving the file's size and modification time as they were."""
    before = path.stat()
    write(path)
    assert path.stat().st_size == before.st_size
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))


def test_a_store_recorded_with_sha256_is_current_until_a_file_changes(
    tmp_path, write_tables, write_files, frames_for, write_s3d, monkeypatch
):
    store, source = Store(tmp_path / "s.zarr"), tmp_path / "feat"
    write_tables(store, "toy", LENGTHS)
    write_files(source, LENGTHS)
    _import(store, source)
    _as_before(store, source)
    manifest = Path(store.path("toy", "manifest.json"))
    old = manifest.read_bytes()
    kinds: list[tuple[str, ...]] = []
    real = feature_scan.scan_batch
    monkeypatch.setattr(
        feature_scan, "scan_batch", lambda paths, k, *a: kinds.append(k) or real(paths, k, *a)
    )
    assert _import(store, source).skipped  # the files hashed with sha256, as recorded: current
    assert manifest.read_bytes() == old and set(kinds) == {("xxh3_128", "sha256")}
    changed = frames_for(2, 33, 8) + 1  # the same size: only a digest tells
    _keep_stat(source / "t0_v002.npy", lambda p: write_s3d(p, changed))
    result = _import(store, source)
    assert not result.skipped
    group = store.group("toy", mode="r")
    offsets = group["offsets"][:]
    assert np.array_equal(group["features"][offsets[2] : offsets[3]], changed)
    entry = store.manifest("toy")["features"]
    assert {input_digest.kind_of(d) for d in entry["inputs"].values()} == {"xxh3_128"}
    assert entry["report"]["hash"] == "xxh3_128 of each whole file"
    assert validate_store(store) == []
    assert _import(store, source).skipped  # and now current in xxh3_128


def test_a_file_changed_with_its_size_and_time_kept_invalidates_the_import(
    tmp_path, write_tables, write_files, frames_for, write_s3d
):
    store, source = Store(tmp_path / "s.zarr"), tmp_path / "feat"
    write_tables(store, "toy", LENGTHS)
    write_files(source, LENGTHS)
    _import(store, source)
    before = store.manifest("toy")["features"]["inputs"]["t0_v003.npy"]
    changed = frames_for(3, 70, 8)
    changed[69, 7] = -changed[69, 7]  # one float of the last frame
    _keep_stat(source / "t0_v003.npy", lambda p: write_s3d(p, changed))
    assert not _import(store, source).skipped
    after = store.manifest("toy")["features"]["inputs"]["t0_v003.npy"]
    assert after != before and after == input_digest.of_bytes((source / "t0_v003.npy").read_bytes())
    group = store.group("toy", mode="r")
    assert np.array_equal(group["features"][group["offsets"][3] : group["offsets"][4]], changed)


def test_a_resume_plan_names_the_digest_algorithm(tmp_path, write_files, monkeypatch):
    """A progress marker's unit inputs are in one algorithm; a marker written with another (as
    every marker before xxh3_128) must not be resumed, so the plan it must match names it."""
    write_files(tmp_path / "feat", [5, 7])
    files: list[str | None] = [str(p) for p in sorted((tmp_path / "feat").iterdir())]
    scans = list(feature_copy.scan_batch([f for f in files if f], (), {})[1])
    config, offsets = ImportConfig("toy", tmp_path / "feat"), np.array([0, 5, 12])
    ours = feature_units.plan_digest(config, files, list(scans), offsets, 8, {})
    monkeypatch.setattr(input_digest, "CURRENT", "sha256")
    assert feature_units.plan_digest(config, files, list(scans), offsets, 8, {}) != ours


def test_a_unit_whose_record_is_not_a_digest_a_file_is_written_again(
    tmp_path, write_tables, write_files
):
    """After a kill -9, a recorded unit whose inputs are not one digest per file (here two
    digests run together, as sha256 records were) is not taken as done."""
    store, source = Store(tmp_path / "s.zarr"), tmp_path / "feat"
    write_tables(store, "toy", LENGTHS)
    write_files(source, LENGTHS)
    proc = subprocess.run(
        [sys.executable, "-c", _CRASHING_RUN, store.root, str(source), "3"],
        capture_output=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    meta = tmp_path / "s.zarr/toy/features/zarr.json"
    body = json.loads(meta.read_text())
    marker = body["attributes"]["clad.import"]
    spanning = next(u for u, r in marker["inputs"].items() if "," in r)  # a unit of 2+ files
    marker["inputs"][spanning] = marker["inputs"][spanning].replace(",", "")
    meta.write_text(json.dumps(body))
    resumed = _import(store, source)
    assert (resumed.resumed_units, resumed.written_units) == (2, 5)
    assert validate_store(store) == [] and _import(store, source).skipped
