"""Checks at the boundary: a table against its contract, and the tables of a dataset together."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc

from schemas.errors import SchemaError
from schemas.tables import (
    META_DATASET,
    META_VERSION,
    SCHEMA_VERSION,
    SPLITS,
    optional_columns,
    schema_for,
)


def validate_table(table: pa.Table, name: str, path: str, dataset: str | None = None) -> None:
    """Raise ``SchemaError`` naming ``path`` and the field if ``table`` breaks its contract
    (optional columns are checked when present)."""
    optional = [f for f in optional_columns(name) if f.name in table.schema.names]
    for field in [*schema_for(name), *optional]:
        if field.name not in table.schema.names:
            raise SchemaError(path, "missing column", field.name)
        actual = table.schema.field(field.name).type
        if actual != field.type:
            raise SchemaError(path, f"type {actual}, expected {field.type}", field.name)
        if not field.nullable and table.column(field.name).null_count:
            raise SchemaError(path, "null values in a non-nullable column", field.name)
    meta = table.schema.metadata or {}
    if META_VERSION not in meta:
        raise SchemaError(path, "no schema version in the table metadata", "clad.schema_version")
    if meta[META_VERSION].decode() != SCHEMA_VERSION:
        found = meta[META_VERSION].decode()
        raise SchemaError(
            path, f"schema version {found}, expected {SCHEMA_VERSION}", "clad.schema_version"
        )
    if dataset is not None and meta.get(META_DATASET, b"").decode() != dataset:
        raise SchemaError(path, f"table is not for dataset {dataset!r}", "clad.dataset")
    if "split" in table.schema.names:
        bad = pc.invert(pc.is_in(table.column("split"), value_set=pa.array(SPLITS)))
        if pc.any(bad).as_py():
            first = table.column("split").filter(bad)[0].as_py()
            raise SchemaError(path, f"unknown split {first!r} (expected one of {SPLITS})", "split")


def check_dense_index(table: pa.Table, column: str, path: str) -> int:
    """Check ``column`` is exactly 0..n-1 in row order; return n."""
    values = table.column(column).to_pylist()
    for position, value in enumerate(values):
        if value != position:
            raise SchemaError(path, f"row {position} has {value}, expected {position}", column)
    return len(values)


def check_references(values: pa.Array | pa.ChunkedArray, n: int, path: str, field: str) -> None:
    """Check every index in ``values`` lies in [0, n)."""
    flat = pc.list_flatten(values) if pa.types.is_list(values.type) else values
    if len(flat) == 0:
        return
    lo, hi = pc.min(flat).as_py(), pc.max(flat).as_py()
    if lo < 0 or hi >= n:
        raise SchemaError(path, f"index out of range [0, {n}): min {lo}, max {hi}", field)


def check_transitions(table: pa.Table, n_actions: int, path: str) -> None:
    """A transitions table's rows are action pairs of the vocabulary, each once, with a count
    of at least 1 (its contract; a negative id would index from the end of a matrix, a negative
    count subtract an edge)."""
    for column in ("from_action", "to_action"):
        check_references(table.column(column), n_actions, path, column)
    counts = table.column("count")
    if len(counts) and pc.min(counts).as_py() < 1:
        bad = pc.filter(counts, pc.less(counts, 1))
        raise SchemaError(
            path, f"{len(bad)} counts below 1, e.g. {bad[0].as_py()}: re-run clad-data transitions",
            "count",
        )  # fmt: skip
    pairs = pc.add(pc.multiply(pc.cast(table.column("from_action"), pa.int64()), n_actions),
                   pc.cast(table.column("to_action"), pa.int64()))  # fmt: skip
    if len(pc.unique(pairs)) != table.num_rows:
        raise SchemaError(path, "an action pair listed twice", "from_action")
    if (
        "first_seen" in table.column_names
        and len(counts)
        and pc.min(table["first_seen"]).as_py() < 0
    ):
        raise SchemaError(path, "a negative rank", "first_seen")
