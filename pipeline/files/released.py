"""Write per-video feature files in the byte format of the released S3D archives.

A released file is a plain pickle of ``{"frames_features": float32 [n_seconds, D], ...}`` under a
``.npy`` name, which the peers' ``np.load(path, allow_pickle=True)["frames_features"]`` reads;
written at protocol 3 with numpy 1's ``numpy.core`` spelling, so equal inputs give equal bytes.
Details: docs/data.md#the-simulated-default-dataset.
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.files.safe_load import FRAMES_KEY

PROTOCOL = 3
_NUMPY2_CORE = "numpy._core."
_NUMPY1_CORE = "numpy.core."


class _Numpy1Pickler(pickle._Pickler):
    """The pure-Python pickler, naming numpy's private globals as numpy 1 does.

    Only the pure-Python pickler lets a subclass choose how a global is spelled (the C one
    always writes the object's own ``__module__``); the arrays' bytes are written in one piece
    either way.
    """

    # the pure-Python pickler's internals (typeshed leaves them out)
    write: Callable[[bytes], object]
    memoize: Callable[[Any], None]

    def save_global(self, obj: Any, name: str | None = None) -> None:
        module = getattr(obj, "__module__", None) or ""
        if not module.startswith(_NUMPY2_CORE):
            super().save_global(obj, name)  # type: ignore[misc]  # not in typeshed's _Pickler
            return
        spelled = _NUMPY1_CORE + module.removeprefix(_NUMPY2_CORE)
        qualname = name or obj.__qualname__
        self.write(pickle.GLOBAL + f"{spelled}\n{qualname}\n".encode())
        self.memoize(obj)


def feature_file_bytes(frames: np.ndarray, extra: Mapping[str, Any] | None = None) -> bytes:
    """The bytes of a released-format feature file: ``frames`` float32 [n, D] under
    ``frames_features``, then ``extra`` (NIV's ``num_steps``, ``steps_ids``, ...) in order."""
    frames = np.ascontiguousarray(frames, dtype=np.float32)
    if frames.ndim != 2:
        raise ValueError(f"frames must be [n, D], got shape {frames.shape}")
    record = {FRAMES_KEY: frames, **(extra or {})}
    buffer = io.BytesIO()
    _Numpy1Pickler(buffer, protocol=PROTOCOL).dump(record)
    return buffer.getvalue()


def write_feature_file(
    path: str | os.PathLike[str], frames: np.ndarray, extra: Mapping[str, Any] | None = None
) -> Path:
    """Write ``path`` (a ``.npy`` name, as the archives use) in the released format."""
    path = Path(path)
    path.write_bytes(feature_file_bytes(frames, extra))
    return path
