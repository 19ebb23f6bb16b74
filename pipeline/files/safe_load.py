"""Load the array files a user hands us without running code from them.

A pickle (raw, or an object ``.npy``) is read by ``safe_pickle.RestrictedUnpickler``; plain
``.npy`` arrays and ``.npz`` archives of plain arrays are read here, each ``.npy`` header checked
against the bytes the file holds before allocating. Every failure is one ``InputError`` naming
the file and the field. Details: docs/reliability.md#hostile-files.
"""

from __future__ import annotations

import io
import math
import os
import tokenize
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.files.safe_pickle import RestrictedUnpickler, unpickle
from schemas import InputError

__all__ = [
    "FeatureFile",
    "FileSteps",
    "RestrictedUnpickler",
    "check_finite",
    "check_frames",
    "load_feature_file",
    "load_object",
    "read_npy_header",
    "split_record",
]

FRAMES_KEY = "frames_features"
STEP_KEYS = ("steps_ids", "steps_starts", "steps_ends")

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_MAX_RATIO = {zipfile.ZIP_STORED: 1, zipfile.ZIP_DEFLATED: 1032}  # deflate's ceiling is 1032:1
_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}


@dataclass(frozen=True)
class FileSteps:
    """Step annotations carried by a feature file (NIV): one entry per step, file order."""

    ids: np.ndarray  # int64 [K], action index (0-based, as PDPP's NIV loader uses them)
    starts: np.ndarray  # float64 [K], seconds
    ends: np.ndarray  # float64 [K], seconds


@dataclass(frozen=True)
class FeatureFile:
    """One video's features, checked: float32 [n_frames, D], all finite."""

    frames: np.ndarray
    steps: FileSteps | None

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def dim(self) -> int:
        return int(self.frames.shape[1])


def load_feature_file(path: str | Path, data: bytes | None = None) -> FeatureFile:
    """Load and check a feature file (``data``: its bytes, when the caller already read them)."""
    path = str(path)
    obj = _parse_file(path, True) if data is None else _parse(path, data, unpickle_ok=True)
    frames, steps = split_record(path, obj)
    return FeatureFile(frames=check_frames(path, frames), steps=steps)


def load_object(path: str | Path, data: bytes | None = None, *, unpickle_ok: bool = True) -> Any:
    """The parsed content of a ``.npy`` / ``.npz`` / pickle file: an array, a dict of arrays
    (``.npz``) or the unpickled object (raw FMB episodes are pickled dicts of arrays, strings
    and dicts). ``unpickle_ok=False`` refuses pickles: plain ``.npy`` and ``.npz`` only."""
    path = str(path)
    if data is None:
        return _parse_file(path, unpickle_ok)
    return _parse(path, data, unpickle_ok=unpickle_ok)


class _FileWindow:
    """Reads of an open file that never ask for more than its ``size`` bytes, as reads of the
    file's bytes in memory would not: a length a pickle or header declares cannot make the read
    allocate beyond what the file holds (``BufferedReader.read(n)`` allocates ``n`` first)."""

    def __init__(self, f: io.BufferedReader, size: int):
        self._f, self._left = f, size

    def read(self, n: int | None = -1) -> bytes:
        data = self._f.read(self._left if n is None or n < 0 or n > self._left else n)
        self._left -= len(data)
        return data

    def readline(self) -> bytes:
        data = self._f.readline(self._left)
        self._left -= len(data)
        return data

    def readinto(self, buffer: Any) -> int:
        n = self._f.readinto(memoryview(buffer).cast("B")[: self._left])
        self._left -= n
        return n

    def tell(self) -> int:
        return self._f.tell()


def _parse_file(path: str, unpickle_ok: bool) -> Any:
    """``_parse`` of the file at ``path``, streamed: a ``.npy`` or pickle is read straight from
    the file (no copy of the whole file in memory first: a third less work per feature file)."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(len(_NPY_MAGIC))
            f.seek(0)
            if head.startswith(_ZIP_MAGIC):
                return _read_npz(path, f.read())
            if head.startswith(_NPY_MAGIC):
                return _read_npy(path, _FileWindow(f, size), size, None, unpickle_ok)
            if not unpickle_ok:
                raise InputError(path, "not a .npy or .npz file (pickles are not accepted here)")
            return unpickle(path, _FileWindow(f, size), size)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or type(exc).__name__})") from exc


def _parse(path: str, data: bytes, unpickle_ok: bool) -> Any:
    if data.startswith(_ZIP_MAGIC):
        return _read_npz(path, data)
    if data.startswith(_NPY_MAGIC):
        return _read_npy(path, io.BytesIO(data), len(data), None, unpickle_ok)
    if not unpickle_ok:
        raise InputError(path, "not a .npy or .npz file (pickles are not accepted here)")
    return unpickle(path, io.BytesIO(data), len(data))


def _read_npy(path: str, f: Any, size: int, member: str | None, unpickle_ok: bool) -> Any:
    """The array in the ``.npy`` stream ``f`` of ``size`` bytes; ``member``: its ``.npz`` name.

    The header's shape x itemsize must fit in the bytes that follow it before anything is
    allocated; an object array is a pickle after the header (refused unless ``unpickle_ok``).
    """
    field = member or "header"
    shape, fortran, dtype = read_npy_header(path, f, field)
    if dtype.hasobject:
        if not unpickle_ok:
            where = "inside an .npz" if member else "here"
            raise InputError(path, f"an object array (a pickle) is refused {where}", field)
        obj = unpickle(path, f, size)
        return obj.item() if isinstance(obj, np.ndarray) and obj.shape == () else obj
    count = math.prod(shape)
    expected, available = count * dtype.itemsize, size - f.tell()
    if expected > available:
        raise InputError(
            path,
            f"header says shape {shape} of {dtype} ({expected} bytes) but {available} bytes "
            "follow it: truncated or corrupt",
            field,
        )
    try:
        buffer = bytearray(expected)
    except MemoryError:
        raise InputError(path, f"{expected} bytes of data do not fit in memory", field) from None
    if f.readinto(buffer) != expected:
        raise InputError(path, f"truncated: fewer than {expected} bytes of data", field)
    try:
        array = np.frombuffer(buffer, dtype=dtype, count=count) if expected else np.empty(0, dtype)
        return array.reshape(shape[::-1]).transpose() if fortran else array.reshape(shape)
    except (ValueError, TypeError) as exc:
        raise InputError(path, f"unreadable array ({_one_line(exc)})", field) from exc


def read_npy_header(path: str, f: Any, field: str = "header") -> tuple[tuple, bool, np.dtype]:
    """The shape, Fortran order and dtype of the ``.npy`` stream ``f`` (read past its header)."""
    try:
        version = np.lib.format.read_magic(f)
        if version not in _HEADER_READERS:
            raise InputError(path, f".npy format version {version} is not supported", field)
        return _HEADER_READERS[version](f)
    # numpy tokenizes a header it cannot parse at once: a TokenError, e.g. for an unclosed bracket
    except (ValueError, TypeError, SyntaxError, EOFError, tokenize.TokenError) as exc:
        raise InputError(path, f"unreadable .npy header ({_one_line(exc)})", field) from exc


def _read_npz(path: str, data: bytes) -> dict[str, np.ndarray]:
    """The ``.npy`` members of an ``.npz``, by name without ``.npy``; plain arrays only."""
    arrays, member = {}, "zip"
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            for info in archive.infolist():
                member = info.filename
                if not member.endswith(".npy"):
                    raise InputError(path, "not an .npy member", member)
                ratio = _MAX_RATIO.get(info.compress_type)
                if ratio and info.file_size > ratio * info.compress_size + 1024:
                    raise InputError(
                        path, f"declares {info.file_size} bytes from {info.compress_size}", member
                    )
                with archive.open(info) as f:
                    arrays[member[:-4]] = _read_npy(path, f, info.file_size, member, False)
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
        raise InputError(path, f"not a readable .npz ({_one_line(exc)})", member) from exc
    return arrays


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"


def split_record(path: str, obj: Any) -> tuple[np.ndarray, FileSteps | None]:
    """The frames array and the optional steps of a parsed file."""
    if isinstance(obj, np.ndarray):
        return obj, None
    if not isinstance(obj, dict):
        raise InputError(path, f"expected an array or a dict, found {type(obj).__name__}")
    if FRAMES_KEY in obj:
        frames = obj[FRAMES_KEY]
    elif len(obj) == 1:
        frames = next(iter(obj.values()))
    else:
        raise InputError(path, f"no {FRAMES_KEY!r} among keys {sorted(map(str, obj))}", FRAMES_KEY)
    return frames, _steps(path, obj)


def _steps(path: str, obj: dict) -> FileSteps | None:
    present = [key for key in STEP_KEYS if key in obj]
    if not present:
        return None
    if len(present) != len(STEP_KEYS):
        missing = sorted(set(STEP_KEYS) - set(present))
        raise InputError(path, f"step arrays incomplete: missing {missing}", missing[0])
    ids, starts, ends = (_numbers(path, obj[key], key) for key in STEP_KEYS)
    if not (len(ids) == len(starts) == len(ends)):
        raise InputError(path, "steps_ids, steps_starts, steps_ends differ in length", "steps_ids")
    if "num_steps" in obj:
        num_steps = _numbers(path, obj["num_steps"], "num_steps")
        if num_steps.size != 1 or num_steps[0] != len(ids):
            raise InputError(
                path, f"num_steps {num_steps.tolist()} but {len(ids)} steps", "num_steps"
            )
    if not np.all(np.mod(ids, 1) == 0):
        raise InputError(path, "non-integer step ids", "steps_ids")
    return FileSteps(
        ids=ids.astype(np.int64), starts=starts.astype(np.float64), ends=ends.astype(np.float64)
    )


def _numbers(path: str, value: Any, key: str) -> np.ndarray:
    """``value`` as a 1-d array of finite real numbers (bool and object arrays refused)."""
    array = None
    if isinstance(value, (np.ndarray, np.generic, int, float, list, tuple)):
        try:
            array = np.asarray(value)
        except (ValueError, TypeError):
            array = None
    if array is None or not (
        np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)
    ):
        kind = array.dtype if array is not None else type(value).__name__
        raise InputError(path, f"expected numbers, found {kind}", key)
    array = array.reshape(-1)
    if not np.isfinite(array).all():
        raise InputError(path, "non-finite values", key)
    return array


def check_frames(path: str, frames: Any) -> np.ndarray:
    """``frames`` as float32 [n, D]; an ``InputError`` naming the file, field and frame if not."""
    if not isinstance(frames, np.ndarray):
        raise InputError(path, f"frames are a {type(frames).__name__}, not an array", FRAMES_KEY)
    if frames.ndim != 2:
        raise InputError(path, f"shape {frames.shape}, expected [n_frames, D]", FRAMES_KEY)
    if not np.issubdtype(frames.dtype, np.floating):
        raise InputError(path, f"dtype {frames.dtype}, expected a float type", FRAMES_KEY)
    if frames.shape[0] == 0:
        raise InputError(path, "no frames", FRAMES_KEY)
    frames = np.ascontiguousarray(frames, dtype=np.float32)
    check_finite(path, frames)
    return frames


def check_finite(path: str, frames: np.ndarray, first_frame: int = 0) -> None:
    """An ``InputError`` naming the first non-finite value of ``frames`` [n, D], which are the
    file's frames from ``first_frame`` on (the import checks each shard's slice of a file)."""
    if np.isfinite(frames).all():
        return
    frame, dim = np.argwhere(~np.isfinite(frames))[0]
    value = frames[frame, dim]
    raise InputError(
        path, f"non-finite value {value} at frame {first_frame + frame} (dim {dim})", FRAMES_KEY
    )
