"""Fixtures of the pipeline's tests."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

VideoWriter = Callable[..., None]


def _write_video(path: Path, frames: np.ndarray, fps: int, codec: str = "mpeg4") -> None:
    """Write uint8 [N, H, W, 3] frames (H, W even) as a video with PyAV."""
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        for rgb in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


@pytest.fixture(scope="session")
def write_video() -> VideoWriter:
    """Writes test videos (the pipeline itself only reads them)."""
    return _write_video
