"""The temporal U-Net denoiser (diffuser / PDPP), with the constraint injected at the mid block.

It convolves over the horizon axis with the plan channels as features. Each level has two
residual blocks (Conv1d -> GroupNorm -> Mish, time embedding added after the first conv, second
conv zero-initialised so a new block starts as its residual path) and a down-/up-sampling conv:
kernel 1 keeps the length T (the paper's config, which lets T = 3 pass three levels), kernel 2 is
PDPP's (T -> T-1 per level). The constraint ``z_c`` [B, mid] is added to every position of the
deepest features before the two mid blocks.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from clad.config import UNetConfig
from clad.diffusion.norm_mish import group_norm_mish


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """t [B] -> [B, dim]."""
        half = self.dim // 2
        freqs = torch.exp(
            torch.arange(half, device=t.device, dtype=torch.float32)
            * -(math.log(10000) / (half - 1))
        )
        angles = t.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel: int, n_groups: int, zero_init: bool = False):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        if zero_init:
            nn.init.zeros_(self.conv.weight)
            assert self.conv.bias is not None  # Conv1d has a bias unless told otherwise
            nn.init.zeros_(self.conv.bias)
        self.norm = nn.GroupNorm(n_groups, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, c_in, L] -> [B, c_out, L]."""
        return group_norm_mish(self.conv(x), self.norm)


class ResidualBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, time_dim: int, cfg: UNetConfig):
        super().__init__()
        self.first = ConvBlock(c_in, c_out, cfg.kernel_size, cfg.n_groups)
        self.second = ConvBlock(c_out, c_out, cfg.kernel_size, cfg.n_groups, zero_init=True)
        self.time = nn.Sequential(nn.Mish(), nn.Linear(time_dim, c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> torch.Tensor:
        """x [B, c_in, L], t_emb [B, time_dim] -> [B, c_out, L]."""
        h = self.first(x) + self.time(t_emb)[:, :, None]
        return self.second(h) + self.skip(x)


class Level(nn.Module):
    """Two residual blocks and an optional resampling conv (down or up)."""

    def __init__(self, c_in: int, c_out: int, time_dim: int, cfg: UNetConfig, resample: nn.Module):
        super().__init__()
        self.block1 = ResidualBlock(c_in, c_out, time_dim, cfg)
        self.block2 = ResidualBlock(c_out, c_out, time_dim, cfg)
        self.resample = resample

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, c_in, L] -> (resampled [B, c_out, L'], skip [B, c_out, L])."""
        h = self.block2(self.block1(x, t_emb), t_emb)
        return self.resample(h), h


class TemporalUNet(nn.Module):
    """x_t [B, T, W], t [B] (, z_c [B, mid]) -> predicted x0 [B, T, W]."""

    def __init__(self, width: int, cfg: UNetConfig):
        super().__init__()
        dims = [width, *(cfg.dim * m for m in cfg.dim_mults)]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        k = cfg.updown_kernel
        time_dim = cfg.dim
        self.time_mlp = nn.Sequential(
            SinusoidalEmbedding(cfg.dim),
            nn.Linear(cfg.dim, cfg.dim * 4),
            nn.Mish(),
            nn.Linear(cfg.dim * 4, cfg.dim),
        )
        self.downs = nn.ModuleList(
            Level(
                c_in, c_out, time_dim, cfg, _down(c_out, k) if i < len(pairs) - 1 else nn.Identity()
            )
            for i, (c_in, c_out) in enumerate(pairs)
        )
        mid = dims[-1]
        self.mid1 = ResidualBlock(mid, mid, time_dim, cfg)
        self.mid2 = ResidualBlock(mid, mid, time_dim, cfg)
        self.ups = nn.ModuleList(
            Level(c_out * 2, c_in, time_dim, cfg, _up(c_in, k))
            for c_in, c_out in reversed(pairs[1:])
        )
        # zero_final: the peers' final block starts at zero (its conv), ours at PyTorch's init
        final = ConvBlock(cfg.dim, cfg.dim, cfg.kernel_size, cfg.n_groups, cfg.zero_final)
        self.final = nn.Sequential(final, nn.Conv1d(cfg.dim, width, 1))
        self.mid_dim = mid

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        constraint: torch.Tensor | None = None,
        channels: slice | None = None,
    ) -> torch.Tensor:
        """x [B, T, W], t [B] int64, constraint [B, mid_dim] or None -> [B, T, W], or only
        the output ``channels`` [B, T, len] (``output``)."""
        h = x.transpose(1, 2)
        t_emb = self.time_mlp(t)
        skips = []
        for level in self.downs:
            h, skip = level(h, t_emb)
            skips.append(skip)
        if constraint is not None:
            h = h + constraint[:, :, None].to(h.dtype)
        h = self.mid2(self.mid1(h, t_emb), t_emb)
        # as in diffuser: the deepest skip meets the mid output, the shallowest goes unused
        for level in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h, _ = level(h, t_emb)
        return output(self.final, h, channels).transpose(1, 2)


def output(final: nn.Sequential, h: torch.Tensor, channels: slice | None) -> torch.Tensor:
    """The final block, then its 1x1 conv for ``channels`` only (None: all): h [B, dim, T] ->
    [B, len, T]. Training asks for the plan's action block: the projection writes the others
    over the prediction, so their outputs (1538 of CrossTask's 1643) would be computed, then
    dropped, and their zero gradients taken back through the conv."""
    block, conv = final
    h = block(h)
    if channels is None:
        return conv(h)
    assert isinstance(conv, nn.Conv1d) and conv.bias is not None  # the U-Nets' output conv
    return F.conv1d(h, conv.weight[channels], conv.bias[channels])


def _down(channels: int, kernel: int) -> nn.Module:
    return nn.Conv1d(channels, channels, kernel, 1, 0)


def _up(channels: int, kernel: int) -> nn.Module:
    return nn.ConvTranspose1d(channels, channels, kernel, 1, 0)
