"""The writable store: atomic writes, manifest commits and the writer lock.

``Store`` is a ``schemas.reader.StoreReader`` that also writes; it is the only module in
``pipeline`` that knows paths. A stage writes its outputs, then its manifest entry last (with a
``digest`` of its inputs and of the stages it reads), under the dataset's writer lock
(``Store.writing``). Details: docs/data.md#the-store,
docs/reliability.md#one-writer-per-dataset-the-lock.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from schemas import SCHEMA_VERSION, StoreError, layout
from schemas.lock import LockTimeout, WriterLock
from schemas.reader import StoreReader
from schemas.tables import with_metadata
from schemas.validate import validate_table

if TYPE_CHECKING:
    import zarr
    import zarr.storage


def hash_files(paths: Iterable[str | Path], root: str | Path | None = None) -> dict[str, str]:
    """sha256 of each file's content, keyed by its path relative to ``root`` (or as given)."""
    digests = {}
    for path in sorted(Path(p) for p in paths):
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        key = str(path.relative_to(root)) if root is not None else str(path)
        digests[key] = h.hexdigest()
    return digests


def checksum_kind(value: str | None) -> str:
    """The kind of a checksum the manifest records: "crc32c" or "sha256" (older stores: all)."""
    return "crc32c" if value is not None and value.startswith(layout.CRC32C) else "sha256"


class _Crc32c:
    """crc32c with hashlib's ``update``/``hexdigest`` (8 hex digits)."""

    def __init__(self) -> None:
        self._value = 0

    def update(self, data: bytes) -> None:
        import google_crc32c

        self._value = google_crc32c.extend(self._value, data)

    def hexdigest(self) -> str:
        return f"{self._value:08x}"


def digest_of(obj: Any) -> str:
    """A stable sha256 of a JSON-able object."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class StageRecord:
    """What made a stage's outputs: enough to tell whether they are up to date."""

    stage: str  # e.g. "ingest", "features", "text:minilm", "windows:kepp_T3"
    inputs: Mapping[str, str]  # input file -> content hash
    params: Mapping[str, Any]  # the stage's config, as JSON
    # stage -> digest it read (None: not committed then, e.g. features for windows --frames)
    upstream: Mapping[str, str | None] = field(default_factory=dict)
    outputs: tuple[str, ...] = ()  # tables and arrays written
    # what the run found (counts, skipped items); recorded, but not part of the digest
    report: Mapping[str, Any] = field(default_factory=dict)
    # checksum of each stored output object (``Store.checksum``), checked by ``validate``
    checksums: Mapping[str, str | None] = field(default_factory=dict)

    @property
    def digest(self) -> str:
        return digest_of(
            {
                "inputs": dict(self.inputs),
                "params": dict(self.params),
                "upstream": dict(self.upstream),
                "code_version": __version__,
                "schema_version": SCHEMA_VERSION,
            }
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "stage": self.stage,
            "digest": self.digest,
            "inputs": dict(self.inputs),
            "params": dict(self.params),
            "upstream": dict(self.upstream),
            "outputs": list(self.outputs),
            "report": dict(self.report),
            "checksums": dict(self.checksums),
            "code_version": __version__,
            "schema_version": SCHEMA_VERSION,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }


class StoreLocked(StoreError):
    """Another writer holds the dataset's writer lock."""


class Store(StoreReader):
    """A store rooted at a local directory or an fsspec URL (``file://``, ``memory://``, ``s3://``):
    everything ``StoreReader`` reads, and the writes.

    ``wait``: seconds a writer waits for another writer's lock before refusing (0: refuse at once).
    """

    def __init__(self, root: str | os.PathLike[str] = layout.DEFAULT_STORE, wait: float = 0.0):
        super().__init__(root)
        self.wait = wait
        self._locks: dict[str, WriterLock] = {}

    # -- tables --------------------------------------------------------------------------
    def write_tables(
        self,
        dataset: str,
        tables: Mapping[str, pa.Table],
        extra_metadata: Mapping[str, Mapping[str, str]] | None = None,
    ) -> None:
        """Validate and write tables; each appears whole or not at all (staged, then renamed)."""
        extra_metadata = extra_metadata or {}
        tables_dir = self.path(dataset, layout.TABLES_DIR)
        staging = self.path(dataset, layout.TABLES_DIR, f".staging-{uuid.uuid4().hex}")
        self.fs.makedirs(staging, exist_ok=True)
        try:
            staged = {}
            for name, table in tables.items():
                meta = dict(extra_metadata.get(name, {}))
                table = table.replace_schema_metadata(None)
                table = table.cast(with_metadata(table.schema, dataset, meta))
                validate_table(table, name, f"{tables_dir}/{name}.parquet", dataset)
                staged[name] = f"{staging}/{name}.parquet"
                pq.write_table(table, staged[name], filesystem=self.fs)
            for name, tmp in staged.items():
                self._replace(tmp, f"{tables_dir}/{name}.parquet")
        finally:
            if self.fs.exists(staging):
                self.fs.rm(staging, recursive=True)

    def _replace(self, src: str, dst: str) -> None:
        if self.local:
            os.replace(src, dst)  # atomic on POSIX
        else:
            if self.fs.exists(dst):
                self.fs.rm(dst)
            self.fs.mv(src, dst)

    # -- the writer lock -----------------------------------------------------------------
    @contextmanager
    def writing(self, dataset: str, stage: str) -> Iterator[None]:
        """Hold ``dataset``'s writer lock while ``stage`` checks, writes and commits.

        Reentrant within this ``Store`` and thread. Waits up to ``self.wait`` seconds, then
        raises ``StoreLocked`` naming the holder; a store that is a file or not writable is a
        ``StoreError`` before anything is written.
        """
        lock = self._locks.get(dataset)
        if lock is None or not lock.held:
            self._check_writable(dataset)
            lock = self._locks.setdefault(dataset, WriterLock(self._lock_file(dataset)))
        try:
            outermost = lock.acquire(stage, self.wait)
        except LockTimeout as exc:
            waited = f"after waiting {self.wait:g} s" if self.wait else "--wait SECONDS to wait"
            raise StoreLocked(
                self.path(dataset),
                f"another writer holds the lock: {exc.holder}; {waited}",
                "lock",
            ) from None
        except OSError as exc:
            raise StoreError(lock.lock_file, f"not writable ({exc.strerror})", "--store") from exc
        try:
            if outermost:
                self._clean_temporaries(dataset)
            yield
        finally:
            lock.release()

    def _lock_file(self, dataset: str) -> str:
        if self.local:
            return self.path(dataset, layout.WRITER_LOCK)
        # no lock on an object store: a local file keyed by the URL (one machine only)
        key = hashlib.sha256(f"{self.url}\n{dataset}".encode()).hexdigest()[:24]
        return str(Path(tempfile.gettempdir()) / "clad-locks" / f"{key}.lock")

    def _check_writable(self, dataset: str) -> None:
        """A local store must be a directory this process can write (checked before writing)."""
        if not self.local:
            return
        tables, folder = Path(self.path(dataset, layout.TABLES_DIR)), Path(self.path(dataset))
        for path in (Path(self.root), folder, tables):
            if path.exists() and not path.is_dir():
                raise StoreError(path, "is a file, not a store directory", "--store")
        nearest = folder
        while not nearest.exists() and nearest.parent != nearest:
            nearest = nearest.parent
        for path in (nearest, tables):
            if path.exists() and not os.access(path, os.W_OK):
                raise StoreError(path, "not writable (a read-only store?)", "--store")

    def _clean_temporaries(self, dataset: str) -> None:
        """Remove what a killed writer left: only a lock holder may, and no one else writes."""
        base = self.path(dataset)
        if self.local:
            for folder, dirs, files in os.walk(base):
                for name in files:
                    if name.endswith(".partial") or name.startswith(f"{layout.MANIFEST}.tmp-"):
                        with suppress(FileNotFoundError):
                            os.unlink(os.path.join(folder, name))
                for name in [d for d in dirs if d.startswith(".staging-")]:
                    shutil.rmtree(os.path.join(folder, name), ignore_errors=True)
                    dirs.remove(name)
            return
        for folder in (base, self.path(dataset, layout.TABLES_DIR)):
            if not self.fs.exists(folder):
                continue
            for entry in self.fs.ls(folder, detail=False):
                name = entry.rstrip("/").rsplit("/", 1)[-1]
                if name.startswith((".staging-", f"{layout.MANIFEST}.tmp-")):
                    self.fs.rm(entry, recursive=True)

    # -- manifest ------------------------------------------------------------------------
    def is_current(self, dataset: str, record: StageRecord) -> bool:
        """True when the stage is committed with exactly these inputs, params and upstream."""
        return self.stage_digest(dataset, record.stage) == record.digest

    def commit(self, dataset: str, record: StageRecord) -> None:
        """Record a stage as done (the last write of every stage), under the writer lock."""
        with self.writing(dataset, record.stage):
            stages = self.manifest(dataset)
            stages[record.stage] = record.to_json()
            self._write_manifest(dataset, stages)

    def uncommit(self, dataset: str, stage: str) -> None:
        """Forget a stage before rewriting its outputs, so a crash mid-way reads as not done."""
        with self.writing(dataset, stage):
            stages = self.manifest(dataset)
            if stage in stages:
                del stages[stage]
                self._write_manifest(dataset, stages)

    def _write_manifest(self, dataset: str, stages: Mapping[str, Any]) -> None:
        """Replace the manifest whole (written to a temporary name, then renamed)."""
        body = json.dumps({"schema_version": SCHEMA_VERSION, "stages": stages}, indent=2)
        path = self.path(dataset, layout.MANIFEST)
        self.fs.makedirs(self.path(dataset), exist_ok=True)
        tmp = f"{path}.tmp-{uuid.uuid4().hex}"
        with self.fs.open(tmp, "w") as f:
            f.write(body)
        self._replace(tmp, path)

    # -- arrays --------------------------------------------------------------------------
    def zarr_store(self) -> zarr.storage.StoreLike:
        """The writable zarr v3 store object for the store root (created when local)."""
        import zarr.storage

        if self.local:
            self.fs.makedirs(self.root, exist_ok=True)
            return zarr.storage.LocalStore(self.root)
        return zarr.storage.FsspecStore.from_url(self.url)

    def group(self, dataset: str, mode: str = "a") -> zarr.Group:
        """The dataset's Zarr group: read-only for ``mode="r"``, else created when missing."""
        import zarr

        if mode == "r":
            return self.read_group(dataset, missing="no array group for this dataset")
        return zarr.open_group(self.zarr_store(), mode="a").require_group(dataset)

    # -- integrity -----------------------------------------------------------------------
    def checksum(self, dataset: str, path: str, kind: str = "sha256") -> str | None:
        """The checksum of the stored objects at ``path`` in the dataset (one object, or every
        object under a folder, names and bytes, metadata ``zarr.json`` and temporaries left out),
        spelled as the manifest records it: ``kind`` "sha256" (hex) or "crc32c" (``CRC32C`` and
        8 hex digits; ``checksum_kind`` tells which a recorded value is). None when nothing is
        stored there (zarr omits chunks that are all fill value)."""
        base = self.path(dataset, path)
        if self.fs.isfile(base):
            files = [base]
        elif self.fs.isdir(base):
            files = sorted(
                f
                for f in self.fs.find(base)
                if not f.endswith(".partial") and f.rsplit("/", 1)[-1] != "zarr.json"
            )
        else:
            return None
        if not files:
            return None
        h = _Crc32c() if kind == "crc32c" else hashlib.sha256()
        for file in files:
            h.update(file[len(base) :].encode())
            with self.fs.open(file, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
        return f"{layout.CRC32C}{h.hexdigest()}" if kind == "crc32c" else h.hexdigest()
