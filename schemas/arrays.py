"""Arrays checked before they are trusted: metadata first, then the chunks, then the values.

The ``zarr.json`` shape and dtype against what the tables and the manifest give, before anything
is read or allocated; every chunk stored (zarr would read a missing one as the fill value, 0)
and, uncompressed, of its exact size, listed without opening any; ids against their vocabulary
and floats finite, vectorised. Details: docs/reliability.md#a-store-from-someone-else-checked-before-it-is-trusted.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from schemas.errors import StoreError
from schemas.objects import stored_objects

if TYPE_CHECKING:
    from zarr.core.array_spec import ArrayConfigParams

    from schemas.reader import Array, StoreReader

# the writers' zarr array config: store a chunk even when it is all fill value, so that a chunk
# not stored is always damage (``check_chunks``) and never a legitimate run of zeros
EVERY_CHUNK: ArrayConfigParams = {"write_empty_chunks": True}


@dataclass(frozen=True)
class Expect:
    """What an array must be, from what the caller knows without reading it."""

    shape: tuple[int, ...]
    kind: str  # "f": float32; "i": an integer type
    why: str  # what the sizes come from, for the message (e.g. "the windows table's rows, T")
    rerun: str  # the command that rewrites the array

    def __post_init__(self) -> None:
        if self.kind not in ("f", "i"):
            raise ValueError(f"kind: 'f' or 'i', got {self.kind!r}")


def check_metadata(array: Array, where: str, field: str, expect: Expect) -> None:
    """The shape and dtype ``zarr.json`` claims are the expected ones (nothing read yet)."""
    shape = tuple(int(n) for n in array.shape)
    if shape != expect.shape:
        raise StoreError(
            where,
            f"shape {list(shape)}, expected {list(expect.shape)} ({expect.why}): "
            f"re-run {expect.rerun}",
            field,
        )
    dtype = np.dtype(str(array.dtype))
    wanted = dtype.kind in "iu" if expect.kind == "i" else dtype == np.float32
    if not wanted:
        kind = "an integer type" if expect.kind == "i" else "float32"
        raise StoreError(where, f"dtype {dtype}, expected {kind}", field)


def check_chunks(reader: StoreReader, where: str, array: Array, field: str, rerun: str) -> None:
    """Every chunk of ``array`` (stored under ``where``) is stored, a regular file, and of the
    size its metadata implies when uncompressed; none is opened."""
    stored = stored_objects(reader, where, field)
    grid = tuple(int(n) for n in array.cdata_shape)
    encode = array.metadata.chunk_key_encoding.encode_chunk_key  # type: ignore[union-attr]
    size = _chunk_bytes(array)
    # stops at the first chunk not stored: at most len(stored) + 1 keys, whatever the shape
    for coords in itertools.product(*(range(n) for n in grid)):
        key = encode(coords)
        if key not in stored:
            raise StoreError(
                f"{where}/{key}",
                f"chunk not stored ({len(stored)} of {math.prod(grid)} are): it would read as "
                f"the fill value {array.fill_value}; re-run {rerun}",
                field,
            )
        if size is not None and stored[key] != size:
            raise StoreError(
                f"{where}/{key}",
                f"chunk of {stored[key]} bytes, expected {size} (truncated?); re-run {rerun}",
                field,
            )


def _chunk_bytes(array: Array) -> int | None:
    """The stored size of every chunk of an uncompressed array (edge chunks are stored whole);
    None when a codec makes the size vary."""
    from zarr.codecs import BytesCodec

    if array.compressors or array.filters or not isinstance(array.serializer, BytesCodec):
        return None
    return math.prod(int(n) for n in array.chunks) * np.dtype(str(array.dtype)).itemsize


def check_ids(values: np.ndarray, n: int, where: str, field: str, vocabulary: str) -> None:
    """Every value of ``values`` is an index into a vocabulary of ``n`` entries."""
    if values.size == 0 or (values.min() >= 0 and values.max() < n):
        return
    bad = (values < 0) | (values >= n)
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    raise StoreError(
        where,
        f"{int(bad.sum())} ids outside [0, {n}) ({vocabulary}), e.g. row {first[0]}: "
        f"{int(values[first])}",
        field,
    )


def check_finite(
    values: np.ndarray, where: str, field: str, rows: np.ndarray | None = None
) -> None:
    """Every value of ``values`` is finite; ``rows``: the array rows of its first axis (None:
    0, 1, ...), to name the first bad one."""
    finite = np.isfinite(values)
    if finite.all():
        return
    first = int(np.argwhere(~finite)[0][0])
    row = int(rows[first]) if rows is not None else first
    raise StoreError(where, f"{int((~finite).sum())} NaN or infinite values, e.g. row {row}", field)


def open_checked(reader: StoreReader, dataset: str, path: str, expect: Expect) -> Array:
    """The array ``path`` of ``dataset``, its metadata and chunks checked (nothing read)."""
    where = reader.path(dataset, path)
    field = path.rsplit("/", 1)[-1]
    array = reader.read_array(dataset, path, f"no such array: re-run {expect.rerun}")
    check_metadata(array, where, field, expect)
    check_chunks(reader, where, array, field, expect.rerun)
    return array


def load_checked(
    reader: StoreReader, dataset: str, path: str, expect: Expect, vocabulary: tuple[int, str] | None
) -> np.ndarray:
    """The whole array, checked: ids in ``range(vocabulary[0])`` (named ``vocabulary[1]``) for
    an integer array, finite values for a float one."""
    values = np.asarray(open_checked(reader, dataset, path, expect)[:])
    where, field = reader.path(dataset, path), path.rsplit("/", 1)[-1]
    if expect.kind == "f":
        check_finite(values, where, field)
    elif vocabulary is not None:
        check_ids(values, vocabulary[0], where, field, vocabulary[1])
    return values
