"""The read-only store: where it lives, what its manifests commit, its tables and its arrays.

``clad`` reads a store only through :class:`StoreReader`; ``pipeline.store.Store`` is a reader
that also writes. A store is a local directory or an fsspec URL (``file://``, ``memory://``,
``s3://``; paths in ``schemas.layout``). Readers take no lock: they trust only what a dataset's
``manifest.json`` commits, and writers replace a manifest whole and write it last.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

import fsspec
import pyarrow as pa
import pyarrow.parquet as pq

from schemas import layout, stages
from schemas.errors import StoreError
from schemas.objects import METADATA, require_regular
from schemas.validate import validate_table

if TYPE_CHECKING:
    import zarr
    import zarr.storage
    from zarr import Array as Array  # re-exported: clad types its handles without zarr

Manifest = dict[str, dict[str, Any]]  # stage name -> its record, as ``pipeline.store`` writes it
T = TypeVar("T")


def parse_manifest(text: str | bytes, path: str) -> Manifest:
    """The stage records of a manifest's text; a truncated or malformed one is a ``StoreError``."""
    try:
        data = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
        raise StoreError(path, f"unreadable manifest ({exc})", "stages") from exc
    records = data.get("stages") if isinstance(data, dict) else None
    if not isinstance(records, dict):
        raise StoreError(path, "manifest has no 'stages' table", "stages")
    for name, record in records.items():
        if not isinstance(record, dict) or not isinstance(record.get("digest"), str):
            raise StoreError(path, "stage record without a digest", f"stages.{name}.digest")
        if not isinstance(record.get("upstream", {}), dict):
            raise StoreError(path, "upstream is not a table", f"stages.{name}.upstream")
    return records


class StoreReader:
    """A store rooted at a local directory or an fsspec URL, read and never written."""

    def __init__(self, root: str | os.PathLike[str] = layout.DEFAULT_STORE):
        self.url = str(root)
        self.fs, self.root = fsspec.core.url_to_fs(self.url)
        protocols = (self.fs.protocol,) if isinstance(self.fs.protocol, str) else self.fs.protocol
        self.local = "file" in protocols

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"

    # -- paths and datasets --------------------------------------------------------------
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
        if self.stage_digest(dataset, stages.INGEST) is None:
            present = ", ".join(self.datasets()) or "none"
            raise StoreError(
                self.path(dataset),
                f"dataset {dataset!r} not ingested (present: {present}): run clad-data ingest",
                "--dataset",
            )

    # -- manifest ------------------------------------------------------------------------
    def manifest(self, dataset: str) -> Manifest:
        """The stage records of a dataset (empty when the dataset has none)."""
        path = self.path(dataset, layout.MANIFEST)
        if not self.fs.exists(path):
            return {}
        require_regular(self, path, "manifest")
        return parse_manifest(self.fs.cat_file(path), path)

    def committed(self, dataset: str) -> Manifest:
        """The stage records of a dataset that must be there: a missing store or dataset is a
        ``StoreError`` naming which."""
        if not self.fs.exists(self.root):
            raise StoreError(
                self.url, "no store here (a relative path is read from the current directory)"
            )
        if not self.fs.exists(self.path(dataset, layout.MANIFEST)):
            where = self.path(dataset, layout.MANIFEST)
            present = ", ".join(self.datasets()) or "none"  # what the user can pick instead
            raise StoreError(
                where, f"dataset {dataset!r} is not in this store (present: {present})", "dataset"
            )
        return self.manifest(dataset)

    def provenance(self, dataset: str) -> dict[str, Any]:
        """Where a dataset's tables came from, as its ingest recorded it (``simulated``, the
        ``generator``, the ``release`` folder, the ``curation``); {} for an older store."""
        record = self.manifest(dataset).get(stages.INGEST) or {}
        found = (record.get("report") or {}).get("provenance")
        return dict(found) if isinstance(found, dict) else {}

    def stage_digest(self, dataset: str, stage: str) -> str | None:
        record = self.manifest(dataset).get(stage)
        return record["digest"] if record else None

    def require_fresh(self, dataset: str, stage: str, command: str) -> str:
        """The digest of committed ``stage``; ``StoreError`` when it is not committed or is stale
        (built from an upstream stage that has changed since), naming ``command`` to re-run."""
        records = self.manifest(dataset)
        where = self.path(dataset, layout.MANIFEST)
        record = records.get(stage)
        if record is None:
            raise StoreError(where, f"no {stage} stage: run {command} first", stage)
        for output in self.missing_outputs(dataset, record):
            raise StoreError(
                output,
                f"committed by the {stage} stage, but missing: re-run {command}",
                stage,
            )
        for upstream, digest in sorted(record.get("upstream", {}).items()):
            current = records.get(upstream, {}).get("digest")
            if current != digest:
                since = "has changed since" if current else "is no longer committed"
                raise StoreError(
                    where,
                    f"{stage} is stale: its {upstream} stage {since}; re-run {command}",
                    stage,
                )
        return str(record["digest"])

    def missing_outputs(self, dataset: str, record: dict[str, Any]) -> list[str]:
        """Where the outputs a committed stage record lists should be, for those not in the
        store (a stage whose outputs are gone must not be trusted)."""
        outputs = [o for o in record.get("outputs", []) if isinstance(o, str)]
        return [self.output_path(dataset, o) for o in outputs if not self._present(dataset, o)]

    def output_path(self, dataset: str, output: str) -> str:
        """Where a stage record's output is: records name a table (``videos``), a table file
        relative to the store (``<dataset>/tables/x.parquet``) or an array or group inside the
        dataset (``windows/kepp_T3``)."""
        if output.endswith(".parquet"):
            return self.path(output)
        if "/" not in output and self.fs.exists(self.table_path(dataset, output)):
            return self.table_path(dataset, output)
        return self.path(dataset, output)

    def _present(self, dataset: str, output: str) -> bool:
        if output.endswith(".parquet"):
            return bool(self.fs.exists(self.path(output)))
        node = self.fs.exists(self.path(dataset, output, METADATA))
        return bool(node) or ("/" not in output and self.has_table(dataset, output))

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
        return bool(self.fs.exists(self.table_path(dataset, table)))

    def read_table(self, dataset: str, table: str, validate: bool = True) -> pa.Table:
        """Read a table; raise ``StoreError`` if it is missing or unreadable, ``SchemaError`` if
        malformed (``validate``: against its contract in ``schemas.tables``)."""
        path = self.table_path(dataset, table)
        if not self.fs.exists(path):
            raise StoreError(path, f"no table {table!r}: run the stage that writes it first")
        require_regular(self, path, table)
        result = _parquet(path, lambda: pq.read_table(path, filesystem=self.fs))
        if validate:
            validate_table(result, table, path, dataset)
        return result

    def table_metadata(self, dataset: str, table: str) -> dict[str, str]:
        """The ``clad.*`` metadata of a table, keys without the prefix."""
        path = self.table_path(dataset, table)
        require_regular(self, path, table)
        schema = _parquet(path, lambda: pq.read_schema(path, filesystem=self.fs))
        meta = schema.metadata or {}
        return {k.decode()[5:]: v.decode() for k, v in meta.items() if k.startswith(b"clad.")}

    def table_rows(self, dataset: str, table: str) -> int:
        """Rows of a table, from its Parquet footer alone."""
        path = self.table_path(dataset, table)
        require_regular(self, path, table)
        return int(_parquet(path, lambda: pq.read_metadata(path, filesystem=self.fs)).num_rows)

    # -- arrays --------------------------------------------------------------------------
    def read_group(
        self, dataset: str, path: str = "", missing: str = "no array group here"
    ) -> zarr.Group:
        """The Zarr group ``path`` of a dataset, read-only; ``StoreError(missing)`` when absent."""
        import zarr

        where = "/".join(p for p in (dataset, path) if p)
        require_regular(self, self.path(where, METADATA))
        try:
            return zarr.open_group(self._read_only(), mode="r", path=where)
        except (FileNotFoundError, zarr.errors.ContainsArrayError) as exc:
            raise StoreError(self.path(where), missing) from exc

    def read_array(self, dataset: str, path: str, missing: str = "no such array") -> zarr.Array:
        """The Zarr array ``path`` of a dataset, read-only; ``StoreError(missing)`` when absent."""
        import zarr

        where = f"{dataset}/{path}"
        require_regular(self, self.path(where, METADATA))
        try:
            return zarr.open_array(self._read_only(), mode="r", path=where)
        except (FileNotFoundError, zarr.errors.NodeTypeValidationError) as exc:
            raise StoreError(self.path(where), missing) from exc

    def _read_only(self) -> zarr.storage.StoreLike:
        import zarr.storage

        if self.local:
            return zarr.storage.LocalStore(self.root, read_only=True)
        return zarr.storage.FsspecStore.from_url(self.url, read_only=True)


def _parquet(path: str, read: Callable[[], T]) -> T:
    """Run a Parquet read; a truncated or foreign file is a one-line ``StoreError``."""
    try:
        return read()
    except (pa.ArrowException, OSError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise StoreError(
            path, f"unreadable Parquet file ({reason}): re-run the stage that writes it"
        ) from exc
