"""Load released per-video feature files without running code from them.

Released S3D features (PDPP, P3IV, ActionDiffusion) are pickled dicts saved under a ``.npy``
name: ``np.load(path, allow_pickle=True)`` would execute whatever the pickle asks for. Here a
pickle is read with ``RestrictedUnpickler``, which admits only numpy arrays, dtypes and scalars
and plain containers; any other global is refused with an ``InputError`` naming the file and the
global. Three formats are accepted:

- a pickled dict (raw pickle or a 0-d object ``.npy``) with ``frames_features`` [n, D] and, for
  NIV, ``num_steps``, ``steps_ids``, ``steps_starts``, ``steps_ends``;
- a plain ``.npy`` float array [n, D] (read without pickle);
- an ``.npz`` with ``frames_features`` (or a single array), plus the optional step arrays.
"""

from __future__ import annotations

import io
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from schemas import InputError

FRAMES_KEY = "frames_features"
STEP_KEYS = ("steps_ids", "steps_starts", "steps_ends")

# (module, name) pairs a feature pickle may reference: array reconstruction and dtypes.
# numpy 2 spells its core ``numpy._core``; files written by numpy 1 say ``numpy.core``.
_NUMPY_GLOBALS = {"_reconstruct", "scalar", "_frombuffer", "ndarray", "dtype"}
_ALLOWED = {
    *(
        (f"{core}.{sub}", name)
        for core in ("numpy.core", "numpy._core")
        for sub in ("multiarray", "numeric")
        for name in _NUMPY_GLOBALS
    ),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("collections", "OrderedDict"),
    ("builtins", "dict"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "bytearray"),
    ("builtins", "complex"),
    ("builtins", "slice"),
    ("_codecs", "encode"),  # how protocol-2 pickles spell bytes
}
_ALLOWED_PREFIXES = ("numpy.dtypes",)  # numpy 2 dtype classes (Float32DType, ...)

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that builds numpy arrays and plain containers, and nothing else."""

    def __init__(self, file: io.BufferedIOBase, path: str):
        super().__init__(file, encoding="latin1")  # latin1: py2-era numpy pickles
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED or module.startswith(_ALLOWED_PREFIXES):
            return super().find_class(module, name)
        raise InputError(
            self._path,
            f"refused to unpickle global {module}.{name}: a feature file may hold only numpy "
            "arrays and plain containers",
            "pickle",
        )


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
    if data is None:
        data = Path(path).read_bytes()
    obj = _parse(path, data)
    frames, steps = _split(path, obj)
    return FeatureFile(frames=check_frames(path, frames), steps=steps)


def _parse(path: str, data: bytes) -> Any:
    if data.startswith(_ZIP_MAGIC):
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    f = io.BytesIO(data)
    if not data.startswith(_NPY_MAGIC):
        return _unpickle(path, f)
    version = np.lib.format.read_magic(f)
    read_header = (
        np.lib.format.read_array_header_1_0
        if version == (1, 0)
        else np.lib.format.read_array_header_2_0
    )
    _, _, dtype = read_header(f)
    if dtype.hasobject:  # an object array is a pickle after the header
        obj = _unpickle(path, f)
        return obj.item() if isinstance(obj, np.ndarray) and obj.shape == () else obj
    f.seek(0)
    return np.lib.format.read_array(f, allow_pickle=False)


def _unpickle(path: str, f: io.BytesIO) -> Any:
    try:
        return RestrictedUnpickler(f, path).load()
    except InputError:
        raise
    except Exception as exc:  # a truncated or foreign file: say so, naming the file
        raise InputError(
            path, f"not a readable feature file ({type(exc).__name__}: {exc})"
        ) from exc


def _split(path: str, obj: Any) -> tuple[np.ndarray, FileSteps | None]:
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
    return np.asarray(frames) if isinstance(frames, np.ndarray) else frames, _steps(path, obj)


def _steps(path: str, obj: dict) -> FileSteps | None:
    present = [key for key in STEP_KEYS if key in obj]
    if not present:
        return None
    if len(present) != len(STEP_KEYS):
        missing = sorted(set(STEP_KEYS) - set(present))
        raise InputError(path, f"step arrays incomplete: missing {missing}", missing[0])
    ids, starts, ends = (np.asarray(obj[key]).reshape(-1) for key in STEP_KEYS)
    if not (len(ids) == len(starts) == len(ends)):
        raise InputError(path, "steps_ids, steps_starts, steps_ends differ in length", "steps_ids")
    if "num_steps" in obj and int(np.asarray(obj["num_steps"])) != len(ids):
        raise InputError(
            path, f"num_steps {int(obj['num_steps'])} but {len(ids)} steps", "num_steps"
        )
    if not np.issubdtype(ids.dtype, np.integer) and not np.all(np.mod(ids, 1) == 0):
        raise InputError(path, "non-integer step ids", "steps_ids")
    return FileSteps(
        ids=ids.astype(np.int64), starts=starts.astype(np.float64), ends=ends.astype(np.float64)
    )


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
    finite = np.isfinite(frames)
    if not finite.all():
        frame, dim = np.argwhere(~finite)[0]
        value = frames[frame, dim]
        raise InputError(path, f"non-finite value {value} at frame {frame} (dim {dim})", FRAMES_KEY)
    return frames


def load_object(path: str | Path, data: bytes | None = None) -> Any:
    """The parsed content of a ``.npy`` / ``.npz`` / pickle file, unpickled as restrictedly as
    feature files are (raw FMB episodes are pickled dicts of arrays, strings and dicts)."""
    path = str(path)
    return _parse(path, Path(path).read_bytes() if data is None else data)
