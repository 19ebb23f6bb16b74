"""The S3D-G video tower of MIL-NCE (Miech et al. 2020, HowTo100M): 16-frame clips -> 512-d.

The layer names follow the released PyTorch port (antoine77340/S3D_HowTo100M), so the released
``s3d_howto100m.pth`` loads with a strict key match (its ``text_module.*`` entries belong to
the text tower and are set aside). The network expects RGB in [0, 1], [B, 3, L, H, W] with L
and H, W even (the space-to-depth stem folds 2x2x2 blocks into channels).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pipeline.encoders.visual.base import (
    EncoderOptions,
    file_sha256,
    resolve_device,
    to_float_pixels,
)
from schemas import InputError

CLIP_LEN = 16
NATIVE_SIZE = 224
TEXT_PREFIX = "text_module."


class STConv3D(nn.Module):
    """Conv3d -> BN -> ReLU; ``separable`` splits k x k x k into 1 x k x k then k x 1 x 1."""

    def __init__(self, c_in: int, c_out: int, kernel, stride=1, padding=0, separable=False):
        super().__init__()
        self.separable = separable and kernel[0] != 1
        if self.separable:
            self.conv1 = nn.Conv3d(
                c_in, c_out, (1, kernel[1], kernel[2]), (1, stride, stride),
                (0, padding, padding), bias=False,
            )  # fmt: skip
            self.bn1 = nn.BatchNorm3d(c_out)
            self.conv2 = nn.Conv3d(
                c_out, c_out, (kernel[0], 1, 1), (stride, 1, 1), (padding, 0, 0), bias=False
            )
            self.bn2 = nn.BatchNorm3d(c_out)
        else:
            self.conv1 = nn.Conv3d(c_in, c_out, kernel, stride, padding, bias=False)
            self.bn1 = nn.BatchNorm3d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, c_in, T, H, W] -> [B, c_out, T', H', W']."""
        x = F.relu(self.bn1(self.conv1(x)))
        if self.separable:
            x = F.relu(self.bn2(self.conv2(x)))
        return x


class SelfGating(nn.Module):
    """S3D-G feature gating: channels scaled by a sigmoid of their spatio-temporal mean."""

    def __init__(self, channels: int):
        super().__init__()
        self.fc = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, C, T, H, W] -> [B, C, T, H, W]."""
        weights = torch.sigmoid(self.fc(x.mean(dim=(2, 3, 4))))
        return weights[:, :, None, None, None] * x


class MaxPool3dSame(nn.Module):
    """Max pooling with TensorFlow's "SAME" padding (zeros, as the released port pads)."""

    def __init__(self, kernel: tuple[int, int, int], stride: tuple[int, int, int]):
        super().__init__()
        pads = []
        for k, s in zip(reversed(kernel), reversed(stride), strict=True):  # F.pad order: W, H, T
            total = max(k - s, 0)
            pads += [total // 2, total - total // 2]
        self.pads = tuple(pads)
        self.pool = nn.MaxPool3d(kernel, stride, ceil_mode=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, C, T, H, W] -> [B, C, ceil(T/st), ceil(H/sh), ceil(W/sw)]."""
        return self.pool(F.pad(x, self.pads))


class InceptionBlock(nn.Module):
    """Four gated branches: 1x1x1; 1x1x1 -> sep 3x3x3 (twice); max pool -> 1x1x1."""

    def __init__(self, c_in: int, b0: int, b1a: int, b1b: int, b2a: int, b2b: int, b3b: int):
        super().__init__()
        self.conv_b0 = STConv3D(c_in, b0, (1, 1, 1))
        self.conv_b1_a = STConv3D(c_in, b1a, (1, 1, 1))
        self.conv_b1_b = STConv3D(b1a, b1b, (3, 3, 3), padding=1, separable=True)
        self.conv_b2_a = STConv3D(c_in, b2a, (1, 1, 1))
        self.conv_b2_b = STConv3D(b2a, b2b, (3, 3, 3), padding=1, separable=True)
        self.maxpool_b3 = nn.MaxPool3d((3, 3, 3), stride=1, padding=1)
        self.conv_b3_b = STConv3D(c_in, b3b, (1, 1, 1))
        self.gating_b0 = SelfGating(b0)
        self.gating_b1 = SelfGating(b1b)
        self.gating_b2 = SelfGating(b2b)
        self.gating_b3 = SelfGating(b3b)
        self.output_dim = b0 + b1b + b2b + b3b

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, c_in, T, H, W] -> [B, output_dim, T, H, W]."""
        b0 = self.gating_b0(self.conv_b0(x))
        b1 = self.gating_b1(self.conv_b1_b(self.conv_b1_a(x)))
        b2 = self.gating_b2(self.conv_b2_b(self.conv_b2_a(x)))
        b3 = self.gating_b3(self.conv_b3_b(self.maxpool_b3(x)))
        return torch.cat((b0, b1, b2, b3), dim=1)


# (name, b0, b1a, b1b, b2a, b2b, b3b) of the inception blocks, or (name, kernel, stride) of
# the max pools between them, in the order the trunk applies them
_TRUNK = (
    ("mixed_3b", 64, 96, 128, 16, 32, 32),
    ("mixed_3c", 128, 128, 192, 32, 96, 64),
    ("maxpool_4a", (3, 3, 3), (2, 2, 2)),
    ("mixed_4b", 192, 96, 208, 16, 48, 64),
    ("mixed_4c", 160, 112, 224, 24, 64, 64),
    ("mixed_4d", 128, 128, 256, 24, 64, 64),
    ("mixed_4e", 112, 144, 288, 32, 64, 64),
    ("mixed_4f", 256, 160, 320, 32, 128, 128),
    ("maxpool_5a", (2, 2, 2), (2, 2, 2)),
    ("mixed_5b", 256, 160, 320, 32, 128, 128),
    ("mixed_5c", 384, 192, 384, 48, 128, 128),
)


class S3DVideo(nn.Module):
    """S3D-G with the space-to-depth stem; mixed_5c averaged, then ``fc`` to ``dim``."""

    def __init__(self, dim: int = 512):
        super().__init__()
        self.conv1 = STConv3D(24, 64, (2, 4, 4), stride=1, padding=(1, 2, 2))
        self.maxpool_2a = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        self.conv_2b = STConv3D(64, 64, (1, 1, 1))
        self.conv_2c = STConv3D(64, 192, (3, 3, 3), padding=1, separable=True)
        self.gating = SelfGating(192)
        self.maxpool_3a = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        channels = 192
        for name, *args in _TRUNK:
            if name.startswith("maxpool"):
                setattr(self, name, MaxPool3dSame(*args))
            else:
                setattr(self, name, InceptionBlock(channels, *args))
                channels = getattr(self, name).output_dim
        self.fc = nn.Linear(channels, dim)

    @staticmethod
    def space_to_depth(x: torch.Tensor) -> torch.Tensor:
        """[B, C, T, H, W] -> [B, 8C, T/2, H/2, W/2], the TPU stem's 2x2x2 folding."""
        b, c, t, h, w = x.shape
        x = x.view(b, c, t // 2, 2, h // 2, 2, w // 2, 2).permute(0, 3, 5, 7, 1, 2, 4, 6)
        return x.reshape(b, 8 * c, t // 2, h // 2, w // 2)

    def forward(self, video: torch.Tensor) -> torch.Tensor:
        """[B, 3, L, H, W] in [0, 1] (L, H, W even) -> [B, dim]."""
        x = self.conv1(self.space_to_depth(video))[:, :, 1:, 1:, 1:]  # TF "SAME" crop
        x = self.maxpool_2a(x)
        x = self.gating(self.conv_2c(self.conv_2b(x)))
        x = self.maxpool_3a(x)
        for name, *_ in _TRUNK:
            x = getattr(self, name)(x)
        return self.fc(x.mean(dim=(2, 3, 4)))


def load_video_weights(model: S3DVideo, path: Path) -> None:
    """Load a state dict (the released file or one we saved), strictly, minus the text tower."""
    if not path.is_file():
        raise InputError(path, "weights file not found", "--weights")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    state = {k.removeprefix("module."): v for k, v in state.items()}
    video = {k: v for k, v in state.items() if not k.startswith(TEXT_PREFIX)}
    try:
        model.load_state_dict(video, strict=True)
    except RuntimeError as exc:
        raise InputError(path, f"not S3D video weights ({exc})", "state_dict") from exc


class S3DVideoEncoder:
    """Clips uint8 [N, 16, H, W, 3] -> float32 [N, 512]; weights must be supplied."""

    name = "s3d"
    kind = "video"
    dim = 512
    clip_len = CLIP_LEN

    def __init__(self, options: EncoderOptions):
        if options.weights is None:
            raise InputError(
                "--weights", "s3d needs a weights file (s3d_howto100m.pth); none is bundled"
            )
        self.options = options
        self.device = resolve_device(options.device)
        self.image_size = options.image_size or NATIVE_SIZE
        self.weights = Path(options.weights)
        model = S3DVideo(self.dim)
        load_video_weights(model, self.weights)
        self.model = model.eval().to(self.device)

    def encode(self, pixels: np.ndarray) -> np.ndarray:
        """uint8 [N, L, H, W, 3] -> float32 [N, 512]."""
        n, length = pixels.shape[:2]
        if length % 2:
            raise ValueError(f"clips need an even number of frames, got {length}")
        with torch.inference_mode():
            flat = pixels.reshape(n * length, *pixels.shape[2:])
            frames = to_float_pixels(flat, self.device, self.image_size)
            side = self.image_size
            clips = frames.view(n, length, 3, side, side).permute(0, 2, 1, 3, 4)
            return self.model(clips.contiguous()).float().cpu().numpy()

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "dim": self.dim,
            "clip_len": self.clip_len,
            "image_size": self.image_size,
            "weights": self.weights.name,
            "weights_sha256": file_sha256(self.weights),
        }
