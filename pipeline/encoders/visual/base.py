"""The visual encoder protocol and the registry that builds an encoder by name.

An encoder turns a batch of uint8 RGB pixels into float32 features, one row per item:

``kind == "image"``  items are frames   uint8 [N, H, W, 3]      -> float32 [N, D]
``kind == "video"``  items are clips    uint8 [N, L, H, W, 3]   -> float32 [N, D]
                     (``L == clip_len`` frames sampled over one second)

Encoders resize on their own device, so callers hand over frames at any resolution. The
registry maps names to ``"module:factory"`` strings: torch and the weights load only when an
encoder is built, never when the CLI starts.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from pipeline.store import hash_files
from schemas import InputError

EncoderKind = Literal["image", "video"]


@dataclass(frozen=True)
class EncoderOptions:
    """How to build an encoder (saved with the features it computes)."""

    weights: Path | None = None  # a weights file; None: the encoder's packaged default
    device: str = "auto"  # "auto" (cuda when there is one), "cpu", "cuda", "cuda:1", ...
    image_size: int | None = None  # input side in pixels; None: the encoder's native size

    def to_json(self) -> dict[str, Any]:
        weights = str(self.weights) if self.weights is not None else None
        return {"weights": weights, "device": self.device, "image_size": self.image_size}


class VisualEncoder(Protocol):
    """What ``features encode`` needs from an encoder."""

    name: str
    kind: EncoderKind
    dim: int  # D, the feature size
    clip_len: int  # frames per item for video encoders (1 for image encoders)
    image_size: int  # the side frames are resized to

    def encode(self, pixels: np.ndarray) -> np.ndarray:
        """uint8 [N, H, W, 3] (image) or [N, L, H, W, 3] (video) -> float32 [N, D]."""
        ...

    def describe(self) -> dict[str, Any]:
        """What to record in the manifest: name, weights file and its hash, sizes."""
        ...


# name -> "module:factory"; a factory takes ``EncoderOptions`` and returns a VisualEncoder
ENCODERS: dict[str, str] = {
    "efficientnet-lite0": "pipeline.encoders.visual.efficientnet:EfficientNetLite0",
    "s3d": "pipeline.encoders.visual.s3d:S3DVideoEncoder",
}


def register_encoder(name: str, target: str) -> None:
    """Make ``"module:factory"`` available as ``--encoder NAME``."""
    ENCODERS[name] = target


def known_encoders() -> list[str]:
    return sorted(ENCODERS)


def get_encoder(name: str, options: EncoderOptions | None = None) -> VisualEncoder:
    """Build the encoder registered under ``name``; ``InputError`` lists the known ones."""
    if name not in ENCODERS:
        raise InputError("--encoder", f"unknown encoder {name!r}; known: {known_encoders()}")
    module_name, attribute = ENCODERS[name].split(":")
    factory = getattr(importlib.import_module(module_name), attribute)
    return factory(options or EncoderOptions())


def resolve_device(device: str) -> str:
    """``"auto"`` becomes ``"cuda"`` when a GPU is visible, else ``"cpu"``.

    A CUDA device on a machine without one is an ``InputError`` naming ``--device``.
    """
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device", f"{device}, but no CUDA device is available")
    return device


def to_float_pixels(pixels: np.ndarray, device: str, size: int):
    """uint8 [N, H, W, 3] -> float32 tensor [N, 3, size, size] in [0, 1] on ``device``.

    The resize happens on the device (bilinear, antialiased) so full-resolution frames
    cross the bus once as uint8, a quarter of the float bytes.
    """
    import torch
    import torch.nn.functional as F

    if pixels.ndim != 4 or pixels.shape[-1] != 3:
        raise ValueError(f"expected uint8 [N, H, W, 3] pixels, got shape {pixels.shape}")
    if not pixels.flags.writeable:  # torch wants to own writable memory
        pixels = pixels.copy()
    x = torch.from_numpy(np.ascontiguousarray(pixels)).to(device, non_blocking=True)
    x = x.permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True)
    return x.clamp_(0.0, 1.0)


def file_sha256(path: Path) -> str:
    """sha256 of a weights file (recorded with the features it made)."""
    (digest,) = hash_files([path]).values()
    return digest
