"""Where a feature file's frames lie, found without reading them; then one read that copies them.

``skim`` parses a feature file (a pickle or an object ``.npy`` of a dict, as the releases are,
or a plain ``.npy``) with ``safe_pickle``'s restricted unpickler, every opcode checked as in a
full load, except that a long byte string is stepped over (its offset kept) instead of read, and
keeps every byte it did read (a file whose every byte but the frames' is that of a file of its
size the same scan skimmed is skimmed as that one). When the frames are the one string stepped
over, float32 little-endian in C order, ``copy_frames`` reads the file once, the frames straight
into the caller's rows, hashes it whole from the same bytes (``input_digest``) and checks that
all the other bytes are those the skim parsed, so the bytes hashed, checked and copied are what
the parse saw. Any other layout (``.npz``, float64, Fortran order, protocol 5 buffers, a small
file, anything the skim refuses) gives None: the caller loads the file whole with ``safe_load``,
whose errors are the ones a user sees. Details: docs/data.md#features.
"""

from __future__ import annotations

import io
import math
import os
import struct
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.files import input_digest
from pipeline.files.safe_load import (
    FRAMES_KEY,
    FileSteps,
    check_finite,
    read_npy_header,
    split_record,
)
from pipeline.files.safe_pickle import RestrictedUnpickler, check_plain
from schemas import InputError

DEFER_BYTES = 1024  # byte strings this long or longer are stepped over (step arrays are shorter)
_NPY_MAGIC = b"\x93NUMPY"
_FLOAT32 = np.dtype("<f4")
_OBJECT = np.dtype(object)  # what a raw pickle holds, as an object .npy does


@dataclass(frozen=True)
class Deferred:
    """A byte string of ``length`` bytes at ``offset`` in the file, left unread."""

    offset: int
    length: int
    framed: bool = False  # inside a protocol-4 frame: a parse reads it with the frame


@dataclass(frozen=True)
class DeferredArray:
    """An array whose data is a ``Deferred`` byte string (its shape and dtype checked)."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran: bool
    data: Deferred


@dataclass(frozen=True)
class Skim:
    """A feature file whose frames are float32 [n_frames, dim] at byte ``frames_at``."""

    size: int  # the file's bytes
    n_frames: int
    dim: int
    frames_at: int
    steps: FileSteps | None
    around: bytes = b""  # every byte of the file but the frames': what the parse read
    framed: bool = False  # the frames lie in a protocol-4 frame (a small pickle): read it whole

    @property
    def frames_end(self) -> int:
        return self.frames_at + self.n_frames * self.dim * 4

    def same_as(self, other: Skim | None) -> bool:
        """True when ``other`` describes the same layout and steps (the file is unchanged)."""
        keys = ("size", "n_frames", "dim", "frames_at", "around", "framed")
        return (
            other is not None
            and all(getattr(self, k) == getattr(other, k) for k in keys)
            and same_steps(self.steps, other.steps)
        )


def same_steps(a: FileSteps | None, b: FileSteps | None) -> bool:
    """True when two files' step annotations are equal (or both absent)."""
    if a is None or b is None:
        return a is b
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("ids", "starts", "ends"))


class _Truncated(Exception):
    """A byte string stepped over would run past the end of the file."""


class _FileSource:
    """An open file read as ``safe_load._FileWindow`` does (never past its ``size``, so a length
    a pickle declares allocates no more than the file holds), which can also step over bytes and
    keeps the bytes read (``seen``)."""

    def __init__(self, f: Any, size: int):
        self._f, self._size, self._pos = f, size, 0
        self.seen: list[bytes] = []

    def read(self, n: int = -1) -> bytes:
        left = self._size - self._pos
        data = self._f.read(left if n < 0 or n > left else n)
        self._pos += len(data)
        self.seen.append(data)
        return data

    def readline(self) -> bytes:
        line = self._f.readline(self._size - self._pos)
        self._pos += len(line)
        self.seen.append(line)
        return line

    def skip(self, n: int) -> None:
        if n > self._size - self._pos:
            raise _Truncated(f"{n} bytes declared, {self._size - self._pos} left")
        self._f.seek(n, os.SEEK_CUR)
        self._pos += n

    def tell(self) -> int:
        return self._pos

    def rewind(self) -> None:
        self._f.seek(0)
        self._pos = 0
        self.seen.clear()


class _Skimmer(RestrictedUnpickler):
    """``RestrictedUnpickler`` stepping over long byte strings: a ``BUILD`` of a plain array from
    one makes a ``DeferredArray``, everything else is refused or built exactly as there."""

    dispatch = dict(RestrictedUnpickler.dispatch)

    def __init__(self, source: _FileSource, path: str):
        super().__init__(source, path)
        self._source = source
        self._frame_at = self._frame_size = 0
        self.deferred: list[Deferred] = []

    def _bytes(self, n: int) -> bytes | Deferred:
        if n < DEFER_BYTES:
            return self.read(n)  # type: ignore[attr-defined]  # bound by load()
        frame = self._unframer.current_frame  # type: ignore[attr-defined]
        if frame is not None and frame.tell() < self._frame_size:
            at = frame.tell()
            if at + n > self._frame_size:
                return self.read(n)  # type: ignore[attr-defined]  # which refuses it, as always
            frame.seek(n, os.SEEK_CUR)
            self.deferred.append(Deferred(self._frame_at + at, n, framed=True))
            return self.deferred[-1]
        self._unframer.current_frame = None  # type: ignore[attr-defined]  # as a read would
        at = self._source.tell()
        self._source.skip(n)
        self.deferred.append(Deferred(at, n))
        return self.deferred[-1]

    def load_frame(self) -> None:
        """``FRAME``, remembering where the frame's bytes start in the file."""
        (size,) = struct.unpack("<Q", self.read(8))  # type: ignore[attr-defined]
        if size > sys.maxsize:
            raise ValueError(f"frame size > sys.maxsize: {size}")
        self._frame_at, self._frame_size = self._source.tell(), size
        self._unframer.load_frame(size)  # type: ignore[attr-defined]

    def load_binbytes(self) -> None:
        (n,) = struct.unpack("<I", self.read(4))  # type: ignore[attr-defined]
        self.stack.append(self._bytes(n))

    def load_binbytes8(self) -> None:
        (n,) = struct.unpack("<Q", self.read(8))  # type: ignore[attr-defined]
        self.stack.append(self._bytes(n))

    def load_build(self) -> None:
        state, inst = self.stack[-1], self.stack[-2]
        if not (type(inst) is np.ndarray and _deferred_state(state)):
            super().load_build()  # refuses a Deferred anywhere else, as it does any non-bytes
            return
        *_, shape, dtype, fortran, data = state
        array = DeferredArray(shape, dtype, bool(fortran), data)
        self.stack.pop()
        self.stack[-1] = array
        memo = self.memo  # type: ignore[attr-defined]  # the pure-Python unpickler's memo
        for key, value in list(memo.items()):  # later references get the array too
            if value is inst:
                memo[key] = array

    dispatch[b"B"[0]] = load_binbytes  # type: ignore[assignment]  # BINBYTES
    dispatch[b"\x8e"[0]] = load_binbytes8  # type: ignore[assignment]  # BINBYTES8
    dispatch[b"b"[0]] = load_build  # type: ignore[assignment]  # BUILD
    dispatch[b"\x95"[0]] = load_frame  # type: ignore[assignment]  # FRAME


def _deferred_state(state: Any) -> bool:
    """``state`` is ``(version, shape, dtype, fortran, Deferred)`` of a plain array that holds
    exactly the deferred bytes."""
    if not (isinstance(state, tuple) and len(state) in (4, 5)):
        return False
    shape, dtype, _fortran, data = state[-4:]
    return (
        isinstance(data, Deferred)
        and isinstance(shape, tuple)
        and all(type(d) is int and d >= 0 for d in shape)
        and isinstance(dtype, np.dtype)
        and not dtype.hasobject
        and data.length == math.prod(shape) * dtype.itemsize
    )


def skim(
    path: str, data: bytes | None = None, parsed: dict[int, Skim] | None = None
) -> Skim | None:
    """The layout of the feature file at ``path`` (``data``: its bytes, when already read), or
    None when its frames are not the one float32 C-order byte string stepped over (load it whole
    instead). ``parsed``: skims to reuse and add to (``_known``), shared by one scan's files."""
    try:
        if data is not None:
            return _layout(path, _FileSource(io.BytesIO(data), len(data)), len(data))
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            found = None if parsed is None else _known(parsed, f, size)
            if found is None:
                f.seek(0)
                found = _layout(path, _FileSource(f, size), size)
                _remember(parsed, found)
            return found
    except Exception:  # noqa: BLE001  # refused or unusual: the whole load decides, in one line
        return None


# Released files of one length differ only in their frames, and a skim (50 us a file of pure
# Python, so serial across threads: 0.14 s of CrossTask's import) reads every byte but the
# frames' and depends on nothing else but the file's size: a file whose other bytes are those
# of a skim of a file of its size would skim the same (``_known``). Compared byte for byte.
_PARSED_MAX = 4096  # skims a scan keeps (each a few hundred bytes)
_AROUND_MAX = 4096  # the longest ``around`` worth keeping (and reading to compare)


def _known(parsed: dict[int, Skim], f: Any, size: int) -> Skim | None:
    """The skim in ``parsed`` of a file of ``size`` whose bytes but the frames' are those of
    the open file ``f``, if there is one."""
    found = parsed.get(size)
    if found is None:
        return None
    head = f.read(found.frames_at)
    if head != found.around[: found.frames_at]:
        return None
    f.seek(found.frames_end)
    return found if head + f.read(size - found.frames_end) == found.around else None


def _remember(parsed: dict[int, Skim] | None, found: Skim | None) -> None:
    """Keep ``found`` in ``parsed`` when it is a released file's plain layout (no steps, which
    differ from video to video; not in a pickle frame) and there is room."""
    if parsed is None or found is None or found.steps is not None or found.framed:
        return
    if len(found.around) <= _AROUND_MAX and len(parsed) < _PARSED_MAX:
        parsed[found.size] = found


def _layout(path: str, source: _FileSource, size: int) -> Skim | None:
    """What ``skim`` returns, read from ``source`` (positioned at the file's start)."""
    npy = source.read(len(_NPY_MAGIC)) == _NPY_MAGIC
    source.rewind()
    obj: Any
    shape, fortran, dtype = read_npy_header(path, source) if npy else ((), False, _OBJECT)
    if dtype.hasobject:
        skimmer = _Skimmer(source, path)
        obj, deferred = skimmer.load(), skimmer.deferred
        check_plain(path, obj, size + 16, leaves=(Deferred, DeferredArray))
        obj = obj.item() if npy and isinstance(obj, np.ndarray) and obj.shape == () else obj
    else:
        at, n = source.tell(), math.prod(shape) * dtype.itemsize
        source.skip(n)
        deferred = [Deferred(at, n)]
        obj = DeferredArray(shape, dtype, fortran, deferred[0])
    frames, steps = (obj, None) if isinstance(obj, DeferredArray) else split_record(path, obj)
    if not (
        isinstance(frames, DeferredArray)
        and deferred == [frames.data]  # nothing else stepped over: the rest was all read
        and len(frames.shape) == 2
        and frames.shape[0] > 0
        and frames.dtype == _FLOAT32
        and not frames.fortran
    ):
        return None
    source.read()  # what follows the pickle: part of the file, so of what must not change
    seen = b"".join(source.seen)
    at, end = frames.data.offset, frames.data.offset + frames.data.length
    around = seen[:at] + seen[end:] if frames.data.framed else seen
    n_frames, dim = frames.shape
    return Skim(size, n_frames, dim, at, steps, around, frames.data.framed)


def copy_frames(path: str, layout: Skim, rows: np.ndarray, lo: int) -> str:
    """Read the file at ``path`` once: frames ``[lo, lo + len(rows))`` into ``rows`` (float32,
    C order), each checked finite; returns the digest of the whole file (``input_digest``).

    Every other byte must be one the skim parsed (``layout.around``), else the file changed
    since it was skimmed (an ``InputError``).
    """
    if layout.framed:
        return _copy_whole(path, layout, rows, lo)
    row_bytes = layout.dim * 4
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size != layout.size:
            raise _changed(path)
        head = f.read(layout.frames_at)
        digest = input_digest.hasher()
        digest.update(head)
        for part in (  # the rows before, this unit's, and after: all hashed, only its kept
            bytearray(lo * row_bytes),
            memoryview(rows).cast("B"),  # type: ignore[arg-type]  # numpy's stubs: 3.12+
            bytearray((layout.n_frames - lo - len(rows)) * row_bytes),
        ):
            if f.readinto(part) != len(part):
                raise _changed(path)
            digest.update(part)
        tail = f.read()
    if head + tail != layout.around:
        raise _changed(path)
    check_finite(path, rows, lo)
    digest.update(tail)
    return input_digest.spell(input_digest.CURRENT, digest.hexdigest())


def _copy_whole(path: str, layout: Skim, rows: np.ndarray, lo: int) -> str:
    """``copy_frames`` of a file whose frames a parse must read (in a small pickle's frame): the
    file read whole once, its rows copied from those bytes."""
    with open(path, "rb") as f:
        data = f.read()
    at, end = layout.frames_at, layout.frames_end
    if len(data) != layout.size or data[:at] + data[end:] != layout.around:
        raise _changed(path)
    frames = np.frombuffer(data, _FLOAT32, (end - at) // 4, at).reshape(-1, layout.dim)
    check_finite(path, frames[lo : lo + len(rows)], lo)
    rows[:] = frames[lo : lo + len(rows)]
    return input_digest.of_bytes(data)


def _changed(path: str) -> InputError:
    return InputError(path, "changed during import: run it again", FRAMES_KEY)
