"""Reading pixels: image files (Pillow, which matplotlib brings) and videos (PyAV).

Videos are sampled on a fixed clock rather than frame by frame, so every second of video gives
exactly ``per_second`` frames whatever its native rate: target j sits at ``(j + 0.5) /
per_second`` seconds and takes the last decoded frame at or before it (the frame on screen at
that moment). Second i of a video lasting up to t_last gives one item, for i = 0..floor(t_last).
Frames are scaled (short side to ``size``) and centre-cropped to ``size x size`` while decoding,
so a long video never sits in memory at full resolution.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from schemas import InputError

if TYPE_CHECKING:
    import av

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
VIDEO_SUFFIXES = (".mp4", ".webm", ".mkv", ".avi", ".mov", ".m4v")


def read_image(path: Path) -> np.ndarray:
    """An image file -> uint8 [H, W, 3] RGB."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.array(image.convert("RGB"), dtype=np.uint8)
    except (OSError, UnidentifiedImageError) as exc:
        raise InputError(path, f"not a readable image ({exc})") from exc


def image_files(folder: Path) -> list[Path]:
    """The image files of a folder in name order (one frame each)."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _open(path: Path) -> av.container.InputContainer:
    import av

    try:
        return av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise InputError(path, f"not a readable video ({exc})") from exc


def _square(frame: av.VideoFrame, size: int) -> np.ndarray:
    """A decoded frame -> uint8 [size, size, 3]: short side scaled to size, centre crop."""
    scale = size / min(frame.width, frame.height)
    width = max(size, round(frame.width * scale))
    height = max(size, round(frame.height * scale))
    rgb = frame.to_ndarray(width=width, height=height, format="rgb24")
    top, left = (height - size) // 2, (width - size) // 2
    return rgb[top : top + size, left : left + size]


def _timed_frames(path: Path, size: int) -> Iterator[tuple[float, np.ndarray]]:
    """(time in seconds, uint8 [size, size, 3]) of each decoded frame, in order."""
    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        rate = float(stream.average_rate or 30)
        for index, frame in enumerate(container.decode(stream)):
            time = frame.time if frame.time is not None else index / rate
            yield float(time), _square(frame, size)
    except IndexError as exc:
        raise InputError(path, "no video stream") from exc
    finally:
        container.close()


def video_seconds(path: Path, per_second: int, size: int) -> Iterator[np.ndarray]:
    """One uint8 [per_second, size, size, 3] array per second of video, in order."""
    held: np.ndarray | None = None
    target, last_time, pending = 0, 0.0, []
    for time, image in _timed_frames(path, size):
        while held is not None and (target + 0.5) / per_second < time:
            pending.append(held)
            target += 1
            if len(pending) == per_second:
                yield np.stack(pending)
                pending = []
        held, last_time = image, time
    if held is None:
        raise InputError(path, "the video has no frames")
    total = (math.floor(last_time) + 1) * per_second
    while target < total:  # the tail of the last second holds the final frame
        pending.append(held)
        target += 1
        if len(pending) == per_second:
            yield np.stack(pending)
            pending = []
