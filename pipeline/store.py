"""The store: the only module in ``pipeline`` that knows paths, atomic writes and the manifest.

A stage commits in two steps: it writes its outputs (tables renamed into place from a staging
name, arrays filled in regions), then records itself in the dataset's ``manifest.json``. The
manifest entry is written last, so an interrupted stage leaves no entry and is simply redone.

Each manifest entry carries a ``digest``: a hash of the stage's input file contents, its
parameters, the code and schema versions, and the digests of the stages it reads. A stage whose
recomputed digest equals the recorded one is up to date; when an upstream stage changes, its
digest changes, and every stage below it is out of date without any bookkeeping.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fsspec
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from schemas import SCHEMA_VERSION, StoreError, layout
from schemas.tables import with_metadata
from schemas.validate import validate_table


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
    upstream: Mapping[str, str] = field(default_factory=dict)  # stage -> digest it read
    outputs: tuple[str, ...] = ()  # tables and arrays written
    # what the run found (counts, skipped items); recorded, but not part of the digest
    report: Mapping[str, Any] = field(default_factory=dict)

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
            "code_version": __version__,
            "schema_version": SCHEMA_VERSION,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }


class Store:
    """A store rooted at a local directory or an fsspec URL (``file://``, ``memory://``, ``s3://``)."""

    def __init__(self, root: str | os.PathLike[str] = layout.DEFAULT_STORE):
        self.url = str(root)
        self.fs, self.root = fsspec.core.url_to_fs(self.url)
        self.local = self.fs.protocol in ("file", ("file", "local")) or "file" in self.fs.protocol

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    # -- paths ---------------------------------------------------------------------------
    def path(self, *parts: str) -> str:
        """A path inside the store, as the store's filesystem spells it."""
        return "/".join([self.root.rstrip("/"), *parts])

    def datasets(self) -> list[str]:
        """The datasets in the store (directories with a manifest)."""
        if not self.fs.exists(self.root):
            return []
        names = []
        for entry in self.fs.ls(self.root, detail=False):
            name = entry.rstrip("/").rsplit("/", 1)[-1]
            if self.fs.exists(self.path(name, layout.MANIFEST)):
                names.append(name)
        return sorted(names)

    def require_dataset(self, dataset: str) -> None:
        """Raise ``StoreError`` unless ``dataset`` has a committed ingest (an unknown name)."""
        if self.stage_digest(dataset, "ingest") is None:
            present = ", ".join(self.datasets()) or "none"
            raise StoreError(
                self.path(dataset),
                f"dataset {dataset!r} not ingested (present: {present}): run clad-data ingest",
                "--dataset",
            )

    # -- tables --------------------------------------------------------------------------
    def table_path(self, dataset: str, table: str) -> str:
        return self.path(layout.table_path(dataset, table))

    def tables(self, dataset: str) -> list[str]:
        """Names of the tables present in the dataset's tables folder, sorted."""
        folder = self.path(dataset, layout.TABLES_DIR)
        if not self.fs.exists(folder):
            return []
        found = self.fs.ls(folder, detail=False)
        return sorted(
            p.rsplit("/", 1)[-1].removesuffix(".parquet") for p in found if p.endswith(".parquet")
        )

    def has_table(self, dataset: str, table: str) -> bool:
        return self.fs.exists(self.table_path(dataset, table))

    def read_table(self, dataset: str, table: str, validate: bool = True) -> pa.Table:
        """Read a table; raise ``StoreError`` if it is missing, ``SchemaError`` if malformed."""
        path = self.table_path(dataset, table)
        if not self.fs.exists(path):
            raise StoreError(path, f"no table {table!r}: run the stage that writes it first")
        result = pq.read_table(path, filesystem=self.fs)
        if validate:
            validate_table(result, table, path, dataset)
        return result

    def table_metadata(self, dataset: str, table: str) -> dict[str, str]:
        """The ``clad.*`` metadata of a table, keys without the prefix."""
        schema = pq.read_schema(self.table_path(dataset, table), filesystem=self.fs)
        meta = schema.metadata or {}
        return {k.decode()[5:]: v.decode() for k, v in meta.items() if k.startswith(b"clad.")}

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

    # -- manifest ------------------------------------------------------------------------
    def manifest(self, dataset: str) -> dict[str, dict[str, Any]]:
        """The stage records of a dataset (empty when the dataset has none)."""
        path = self.path(dataset, layout.MANIFEST)
        if not self.fs.exists(path):
            return {}
        with self.fs.open(path, "r") as f:
            try:
                return json.load(f)["stages"]
            except (ValueError, KeyError) as exc:
                raise StoreError(path, f"unreadable manifest ({exc})", "stages") from exc

    def stage_digest(self, dataset: str, stage: str) -> str | None:
        record = self.manifest(dataset).get(stage)
        return record["digest"] if record else None

    def is_current(self, dataset: str, record: StageRecord) -> bool:
        """True when the stage is committed with exactly these inputs, params and upstream."""
        return self.stage_digest(dataset, record.stage) == record.digest

    def commit(self, dataset: str, record: StageRecord) -> None:
        """Record a stage as done (the last write of every stage)."""
        stages = self.manifest(dataset)
        stages[record.stage] = record.to_json()
        self._write_manifest(dataset, stages)

    def uncommit(self, dataset: str, stage: str) -> None:
        """Forget a stage before rewriting its outputs, so a crash mid-way reads as not done."""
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
    def zarr_store(self):
        """The zarr v3 store object for the store root."""
        import zarr.storage

        if self.local:
            self.fs.makedirs(self.root, exist_ok=True)
            return zarr.storage.LocalStore(self.root)
        return zarr.storage.FsspecStore.from_url(self.url)

    def group(self, dataset: str, mode: str = "a"):
        """The dataset's Zarr group (created when ``mode`` allows)."""
        import zarr

        root = zarr.open_group(self.zarr_store(), mode="a" if mode != "r" else "r")
        if mode == "r":
            if dataset not in root:
                raise StoreError(self.path(dataset), "no array group for this dataset")
            return root[dataset]
        return root.require_group(dataset)
