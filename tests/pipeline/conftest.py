"""Fixtures of the pipeline's tests, beside the builders' (``tests/builders``, loaded by
``tests/conftest.py``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

VideoWriter = Callable[..., None]
SIMULATED_DIM = 4  # simulated feature dim: small, since the rules and counts do not depend on it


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


@pytest.fixture(scope="session")
def simulated_features(frames_for, write_s3d) -> Callable[[Path, list[Path]], Path]:
    """``simulated_features(out, annotations)``: one S3D-format file per annotated video, as long
    as its steps need, with exceptions (prepare's tests serve or archive them)."""

    def simulate(out: Path, annotations: list[Path]) -> Path:
        out.mkdir(parents=True)
        for i, csv in enumerate(sorted(annotations)):
            rows = [line.split(",") for line in csv.read_text().split("\n") if line.strip()]
            if i % 41 == 0:
                continue  # no feature file: dropped as missing_features
            n = math.ceil(max(float(r[2]) for r in rows)) + 3
            if i % 53 == 0:
                n = max(math.floor(float(rows[0][1])), 3)  # the first step starts past the end
            write_s3d(out / f"{csv.stem}.npy", frames_for(i, n, SIMULATED_DIM))
        return out

    return simulate
