"""One shard of the ``features`` array, encoded here: the bytes zarr-python writes, faster.

An uncompressed shard is its rows' bytes followed by an index, so the import fills one buffer per
shard, takes its crc32c in memory and writes it whole, without zarr-python's per-chunk copies.
``ShardFormat.of`` refuses an array whose metadata says anything else.
Details: docs/data.md#features, docs/benchmarks.md#import-speed.
"""

from __future__ import annotations

import contextlib
import json
import os
import uuid
from dataclasses import dataclass

import google_crc32c
import numpy as np

from schemas import StoreError
from schemas.layout import CRC32C

NO_CHUNK = np.iinfo(np.uint64).max
_LITTLE = {"name": "bytes", "configuration": {"endian": "little"}}


@dataclass(frozen=True)
class ShardFormat:
    """Rows per inner chunk and per shard of a float32 ``[N, dim]`` array, one chunk wide."""

    chunk_rows: int
    shard_rows: int
    dim: int

    @classmethod
    def of(cls, array) -> ShardFormat:
        """The format of a zarr ``array``; a ``StoreError`` unless it is the layout encoded here."""
        shard_rows, dim = array.shards
        found = json.loads(json.dumps(array.metadata.to_dict(), default=str))  # tuples: lists
        fmt = cls(array.chunks[0], shard_rows, dim)
        expected = {
            "data_type": "float32",
            "fill_value": 0.0,
            "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
            "codecs": [fmt._codec()],
        }
        for key, value in expected.items():
            if found.get(key) != value or array.chunks[1] != dim:
                raise StoreError(
                    str(array.store_path),
                    f"{key} is {found.get(key)}: the importer writes only uncompressed float32 "
                    "shards one chunk wide (re-run with --force to recreate the array)",
                    key,
                )
        return fmt

    def _codec(self) -> dict:
        return {
            "name": "sharding_indexed",
            "configuration": {
                "chunk_shape": [self.chunk_rows, self.dim],
                "codecs": [_LITTLE],
                "index_codecs": [_LITTLE, {"name": "crc32c"}],
                "index_location": "end",
            },
        }

    @staticmethod
    def key(index: int) -> str:
        """The shard's object name under the array (``default`` chunk keys, ``/``)."""
        return f"c/{index}/0"

    def buffer(self, n_rows: int, backing: np.ndarray | None = None) -> np.ndarray:
        """uint8 room for ``n_rows`` rows (rounded up to whole chunks, the padding zeroed) and the
        index; ``rows(room)`` is where the rows go. ``backing``: uint8 memory to reuse (the room
        is a view of its start), else a new buffer."""
        used = -(-n_rows // self.chunk_rows)
        size = used * self.chunk_rows * self.dim * 4 + self._index_bytes
        room = np.empty(size, np.uint8) if backing is None else backing[:size]
        self.rows(room)[n_rows:] = 0
        return room

    @property
    def shard_bytes(self) -> int:
        """The largest room ``buffer`` makes: a whole shard and its index."""
        return self.shard_rows * self.dim * 4 + self._index_bytes

    def rows(self, room: np.ndarray) -> np.ndarray:
        """The float32 ``[whole chunks x chunk_rows, dim]`` view of ``room`` the rows go into."""
        return room[: room.size - self._index_bytes].view("<f4").reshape(-1, self.dim)

    def encode(self, room: np.ndarray) -> bytes | np.ndarray | None:
        """The shard's bytes once ``rows(room)`` holds its rows (None: every chunk is fill).

        The index goes into ``room``'s tail, so in the usual case (no chunk all zero) the shard
        is ``room`` itself, not a copy.
        """
        chunks = self.rows(room).view(np.uint32).reshape(-1, self.chunk_rows * self.dim)
        present = _present(chunks, self.dim)
        if not present.any():
            return None
        size = np.uint64(chunks.shape[1] * 4)
        index = np.full((self.shard_rows // self.chunk_rows, 2), NO_CHUNK, np.uint64)
        stored = index[: len(chunks)]  # the chunks past the array's end stay absent
        stored[present, 0] = np.arange(int(present.sum()), dtype=np.uint64) * size
        stored[present, 1] = size
        tail = index.astype("<u8").tobytes()
        tail += np.uint32(google_crc32c.value(tail)).astype("<u4").tobytes()
        if present.all():
            room[room.size - self._index_bytes :] = np.frombuffer(tail, np.uint8)
            return room
        return chunks[present].tobytes() + tail

    @property
    def _index_bytes(self) -> int:
        return 16 * (self.shard_rows // self.chunk_rows) + 4


def _present(chunks: np.ndarray, lead: int) -> np.ndarray:
    """``chunks.any(axis=1)`` (which chunks have a bit set), reading whole only the chunks whose
    first ``lead`` words are all zero: those tell for nearly every chunk of real features, and a
    full pass over each 32 MiB shard was 0.05 CPU s of a 1.7 GB import."""
    present = np.asarray(chunks[:, :lead].any(axis=1))  # an array (the stubs say maybe a bool)
    for i in np.flatnonzero(~present):
        present[i] = chunks[i].any()
    return present


def write_file(path: str, shard: bytes | np.ndarray | None) -> None:
    """Store ``shard`` at the local ``path`` as zarr's ``LocalStore`` does (a ``.partial``, then a
    rename: atomic), without importing zarr; None deletes any stored shard, as zarr-python does
    for an all-fill shard."""
    if shard is None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        return
    os.makedirs(os.path.dirname(path), exist_ok=True)
    partial = f"{path}.{uuid.uuid4().hex}.partial"  # what Store._clean_temporaries removes
    try:
        with open(partial, "wb") as f:
            f.write(shard)  # type: ignore[arg-type]  # an ndarray is a buffer (stubs: 3.12+)
        os.replace(partial, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(partial)
        raise


def write(zarr_store, key: str, shard: bytes | np.ndarray | None) -> None:
    """Store ``shard`` at ``key`` through zarr's store (an object store); None deletes any
    stored shard, as zarr-python does for an all-fill shard."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    if shard is None:
        sync(zarr_store.delete(key))
        return
    data = shard if isinstance(shard, np.ndarray) else np.frombuffer(shard, np.uint8)
    sync(zarr_store.set(key, default_buffer_prototype().buffer.from_array_like(data)))


def checksum(shard: bytes | np.ndarray) -> str:
    """``Store.checksum(..., "crc32c")`` of a one-object path holding ``shard``: its crc32c,
    computed from the bytes about to be written (hardware crc32c: ~14 GB/s, sha256 ~2 GB/s)."""
    return f"{CRC32C}{google_crc32c.value(shard):08x}"
