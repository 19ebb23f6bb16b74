"""The import's speed changes change no byte: shards, checksums, inputs and loaded arrays.

The changes that made ``features import`` faster (benchmarks/store_read.py): shards encoded by
``feature_shards`` instead of zarr-python's sharding codec and checksummed with crc32c as they
are written, feature files parsed straight from the file instead of from a copy in memory, and
one read per file (a skim, then frames read straight into their shard, hashed from the same
bytes). Each is compared here with what it replaced: zarr-python writing the same array, the
scan that read and checked every file first, and ``load_feature_file`` of the file's bytes.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path

import google_crc32c
import numpy as np
import pytest
import xxhash
import zarr

from pipeline.distributed import SchedulerConfig
from pipeline.files.safe_load import load_feature_file, load_object
from pipeline.stages import feature_scan, features_import
from pipeline.stages.feature_shards import ShardFormat, checksum
from pipeline.stages.features_import import ImportConfig, import_features
from pipeline.store import Store
from pipeline.validate import validate_store
from schemas import InputError, StoreError

LENGTHS = [50, 0, 33, 70, 5, 41]  # 199 frames; video 1 has no file


def zarr_array(root: Path, rows: np.ndarray, chunk: int, shard: int, **kw) -> zarr.Array:
    """``rows`` written by zarr-python itself, shard by shard, as the import wrote them before."""
    array = zarr.open_group(zarr.storage.LocalStore(root), mode="w").create_array(
        "features",
        shape=rows.shape,
        chunks=(chunk, rows.shape[1]),
        shards=(shard, rows.shape[1]),
        dtype="float32",
        fill_value=0.0,
        **{"compressors": None, **kw},
    )
    for start in range(0, len(rows), shard):
        array[start : start + shard] = rows[start : start + shard]
    return array


def encoded(fmt: ShardFormat, rows: np.ndarray) -> list[bytes | None]:
    """Every shard of ``rows`` as ``feature_shards`` encodes it."""
    shards = []
    for start in range(0, len(rows), fmt.shard_rows):
        part = rows[start : start + fmt.shard_rows]
        room = fmt.buffer(len(part))
        fmt.rows(room)[: len(part)] = part
        shard = fmt.encode(room)
        shards.append(None if shard is None else bytes(shard))
    return shards


def stored(root: Path, n_shards: int) -> list[bytes | None]:
    files = [root / "features" / "c" / str(i) / "0" for i in range(n_shards)]
    return [f.read_bytes() if f.is_file() else None for f in files]


def _rows(n: int, dim: int, zero: slice | None = None, negative_zero: slice | None = None):
    rows = np.random.default_rng(n).random((n, dim), dtype=np.float32) + np.float32(0.5)
    if zero is not None:
        rows[zero] = 0.0
    if negative_zero is not None:
        rows[negative_zero] = -0.0
    return rows


@pytest.mark.parametrize(
    ("rows", "chunk", "shard"),
    [
        (_rows(199, 8), 8, 32),  # partial last chunk and shard
        (_rows(100, 4), 8, 24),  # 3 chunks a shard: not a power of two
        (_rows(64, 3, zero=slice(8, 16)), 8, 32),  # a chunk of zeros: left out
        (_rows(64, 3, zero=slice(8, 15)), 8, 32),  # a chunk zero but for its last row: kept
        (_rows(64, 3, negative_zero=slice(8, 16)), 8, 32),  # -0.0 is not the fill value: kept
        (_rows(70, 2, zero=slice(32, 64)), 8, 32),  # a whole shard of zeros: not stored
        (_rows(20, 5, zero=slice(16, 20)), 8, 32),  # the padded last chunk all zero
        (_rows(512, 16), 128, 512),  # the defaults' shape: one full shard
    ],
)
def test_a_shard_is_the_bytes_zarr_python_writes(tmp_path, rows, chunk, shard):
    array = zarr_array(tmp_path / "z", rows, chunk, shard)
    fmt = ShardFormat.of(array)
    assert fmt == ShardFormat(chunk, shard, rows.shape[1])
    n_shards = -(-len(rows) // shard)
    theirs = stored(tmp_path / "z", n_shards)
    assert encoded(fmt, rows) == theirs
    assert [None if s is None else checksum(s) for s in theirs] == [
        None if s is None else _crc32c(s) for s in theirs
    ]


def _crc32c(data: bytes) -> str:
    return f"crc32c:{google_crc32c.value(data):08x}"


def test_an_array_in_another_layout_is_refused(tmp_path):
    compressed = zarr_array(
        tmp_path / "z", _rows(40, 4), 8, 16, compressors=zarr.codecs.ZstdCodec()
    )
    with pytest.raises(StoreError, match="codecs is"):
        ShardFormat.of(compressed)


def _import(store: Store, source: Path, **kw):
    config = ImportConfig(
        "toy", source, chunk_frames=8, shard_frames=24, allow_missing=True,
        scheduler=SchedulerConfig("threads", workers=2), **kw,
    )  # fmt: skip
    return import_features(store, config)


def test_an_import_stores_zarr_pythons_shards_and_their_checksums(
    tmp_path, write_tables, write_files
):
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", LENGTHS)
    files = write_files(tmp_path / "feat", LENGTHS)
    _import(store, tmp_path / "feat")
    reference = zarr_array(tmp_path / "z", np.concatenate(list(files.values())), 8, 24)
    n_shards = -(-reference.shape[0] // 24)
    root = Path(store.root) / "toy"
    assert stored(root, n_shards) == stored(tmp_path / "z", n_shards)
    entry = store.manifest("toy")[features_import.STAGE]
    assert entry["checksums"] == {
        f"features/c/{i}/0": _crc32c(shard)
        for i, shard in enumerate(stored(tmp_path / "z", n_shards))
    }
    assert all(store.checksum("toy", p, "crc32c") == c for p, c in entry["checksums"].items())
    assert entry["inputs"] == {
        p.name: f"xxh3_128:{xxhash.xxh3_128_hexdigest(p.read_bytes())}"
        for p in (tmp_path / "feat").iterdir()
    }
    assert validate_store(store) == []


def test_a_first_import_skims_and_a_reimport_checks_first_and_they_record_the_same(
    tmp_path, write_files, write_tables
):
    """A first import only skims (each file then read once, into its shard); a stale committed
    one reads and checks every file before writing: the manifests' inputs, checksums and
    report agree."""
    write_files(tmp_path / "old", LENGTHS)
    write_files(tmp_path / "new", [n + (row == 3) for row, n in enumerate(LENGTHS)])
    reimport, first = Store(tmp_path / "re.zarr"), Store(tmp_path / "first.zarr")
    for store in (reimport, first):
        write_tables(store, "toy", LENGTHS)
    _import(reimport, tmp_path / "old")
    scans = []
    real = feature_scan.scan_batch
    feature_scan.scan_batch = lambda paths, kinds, *a: scans.append(kinds) or real(paths, kinds, *a)
    try:
        _import(reimport, tmp_path / "new")  # a committed entry, not current: read first
        assert set(scans) == {("xxh3_128",)}
        scans.clear()
        _import(first, tmp_path / "new")  # nothing committed: skimmed
        assert set(scans) == {()}
    finally:
        feature_scan.scan_batch = real
    ours, theirs = (_entry(s) for s in (first, reimport))
    assert ours == theirs and ours["inputs"] and ours["checksums"]


def _entry(store: Store) -> dict:
    """The features manifest entry, less when it ran and where from."""
    entry = dict(store.manifest("toy")[features_import.STAGE])
    del entry["time"]
    entry["report"] = {k: v for k, v in entry["report"].items() if k != "source"}
    return entry


def _feature_files(
    tmp_path: Path, frames_for: Callable[..., np.ndarray], write_s3d: Callable[..., Path]
) -> list[Path]:
    """Every accepted layout, and broken ones, of one video's features."""
    frames = frames_for(3, 12, 5)
    steps = {"num_steps": 2, "steps_ids": [1, 2], "steps_starts": [0.5, 3], "steps_ends": [2, 9]}
    paths = [
        write_s3d(tmp_path / "s3d.npy", frames),
        write_s3d(tmp_path / "niv.npy", frames, steps),
    ]
    np.save(tmp_path / "plain.npy", frames)
    np.save(tmp_path / "fortran.npy", np.asfortranarray(frames.astype(">f8")))
    np.savez(tmp_path / "arrays.npz", frames_features=frames, **steps)
    (tmp_path / "raw.pkl").write_bytes(pickle.dumps({"frames_features": frames}, protocol=2))
    (tmp_path / "cut.npy").write_bytes(paths[0].read_bytes()[:-5000])
    (tmp_path / "header.npy").write_bytes((tmp_path / "plain.npy").read_bytes()[:-4])
    (tmp_path / "nan.npy").write_bytes((tmp_path / "plain.npy").read_bytes()[:-4] + b"\0\0\xc0\x7f")
    (tmp_path / "empty.npy").write_bytes(b"")
    evil = b"cos\nsystem\n(S'true'\ntR."
    (tmp_path / "evil.npy").write_bytes(evil)
    names = ("plain", "fortran", "arrays", "raw", "cut", "header", "nan", "empty", "evil")
    suffix = {"arrays": ".npz", "raw": ".pkl"}
    return paths + [tmp_path / f"{n}{suffix.get(n, '.npy')}" for n in names]


def _outcome(load, path: Path):
    try:
        loaded = load(path)
    except InputError as exc:
        return str(exc)
    steps = None if loaded.steps is None else [a.tolist() for a in vars(loaded.steps).values()]
    return loaded.frames.dtype.str, loaded.frames.tolist(), steps


def test_a_file_parsed_as_it_is_read_loads_as_its_bytes_do(tmp_path, frames_for, write_s3d):
    loaded = {"s3d", "niv", "plain", "fortran", "arrays", "raw"}
    for path in _feature_files(tmp_path, frames_for, write_s3d):
        streamed = _outcome(load_feature_file, path)
        assert streamed == _outcome(lambda p: load_feature_file(p, p.read_bytes()), path), path
        assert isinstance(streamed, tuple) == (path.stem in loaded), (path, streamed)
    words = tmp_path / "words.npy"
    np.save(words, np.array(["cut", "pour"], dtype=object), allow_pickle=True)
    for path in (words, tmp_path / "evil.npy", tmp_path / "plain.npy"):
        for unpickle_ok in (True, False):
            streamed = _object(path, None, unpickle_ok)
            assert streamed == _object(path, path.read_bytes(), unpickle_ok), (path, unpickle_ok)
    assert "cannot read (No such file or directory)" in _object(tmp_path / "no.npy", None, True)


def _object(path: Path, data: bytes | None, unpickle_ok: bool) -> str:
    try:
        return repr(load_object(path, data, unpickle_ok=unpickle_ok))
    except InputError as exc:
        return str(exc)
