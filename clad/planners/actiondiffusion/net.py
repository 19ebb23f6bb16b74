"""ActionDiffusion's denoiser: the temporal U-Net with self-attention over the horizon.

Each level is residual block → attention → residual block → 1×1 resampling, so the length T never
changes; its conv blocks pad by 1 whatever the kernel, as its code's do, so attention also sees
one padded position. Without the attention blocks this is the paper-size U-Net of
``clad.diffusion.unet``. Details: docs/planners/actiondiffusion.md#what-it-is.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from clad.diffusion.norm_mish import group_norm_mish
from clad.diffusion.unet import SinusoidalEmbedding, output
from clad.planners.actiondiffusion.options import AttentionUNetConfig

ZeroInit = Literal["none", "conv", "all"]


class PaddedConvBlock(nn.Module):
    """Conv1d (padding 1) → GroupNorm → Mish; ``zero``: "conv" zeroes the conv, "all" the block."""

    def __init__(self, c_in: int, c_out: int, kernel: int, n_groups: int, zero: ZeroInit = "none"):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=1)
        self.norm = nn.GroupNorm(n_groups, c_out)
        zeroed: list[nn.Module] = []
        if zero in ("conv", "all"):
            zeroed.append(self.conv)
        if zero == "all":
            zeroed.append(self.norm)
        for module in zeroed:
            for p in module.parameters():
                nn.init.zeros_(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, c_in, L] -> [B, c_out, L + 3 - kernel]."""
        return group_norm_mish(self.conv(x), self.norm)


class AttentionBlock(nn.Module):
    """Multi-head self-attention over the horizon, added to its input."""

    def __init__(self, channels: int, heads: int, n_groups: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.GroupNorm(n_groups, channels)
        self.qkv = PaddedConvBlock(channels, 3 * channels, 2, n_groups)
        self.out = PaddedConvBlock(channels, channels, 4, n_groups, zero="all")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, C, T] -> [B, C, T]."""
        batch, channels, _ = x.shape
        qkv = self.qkv(self.norm(x.float()).to(x.dtype))  # [B, 3C, T + 1]
        qkv = qkv.reshape(batch * self.heads, 3 * channels // self.heads, qkv.shape[-1])
        q, k, v = qkv.chunk(3, dim=1)  # each [B·H, C/H, T + 1]
        scale = 1.0 / math.sqrt(math.sqrt(q.shape[1]))
        weights = torch.einsum("bct,bcs->bts", q * scale, k * scale).float().softmax(dim=-1)
        h = torch.einsum("bts,bcs->bct", weights.to(v.dtype), v)
        return x + self.out(h.reshape(batch, channels, h.shape[-1]))


class Dropout(nn.Module):
    """``nn.Dropout``'s function: each value kept with probability 1 - p and scaled by 1/(1 - p).

    On a CPU its mask is drawn as uniform numbers below 1 - p: torch's CPU ``bernoulli_`` draws
    one value at a time, 4x slower than ``rand_like`` (a tenth of ActionDiffusion's step at
    ``small``). The same distribution from the same generator, another stream; on a GPU, torch's.
    """

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [...] -> [...]."""
        if not self.training or self.p == 0.0 or x.device.type != "cpu":
            return F.dropout(x, self.p, self.training)
        if self.p >= 1.0:
            return torch.zeros_like(x)
        keep = torch.rand_like(x) < 1.0 - self.p
        return x * keep * (1.0 / (1.0 - self.p))


class DropoutResidualBlock(nn.Module):
    """Two conv blocks with the time embedding after the first; Dropout on the skip input."""

    def __init__(self, c_in: int, c_out: int, time_dim: int, cfg: AttentionUNetConfig):
        super().__init__()
        self.first = PaddedConvBlock(c_in, c_out, 3, cfg.n_groups)
        self.second = PaddedConvBlock(c_out, c_out, 3, cfg.n_groups, zero="conv")
        self.time = nn.Sequential(nn.Mish(), nn.Linear(time_dim, c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.dropout = Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> torch.Tensor:
        """x [B, c_in, T], t_emb [B, time_dim] -> [B, c_out, T]."""
        h = self.first(x) + self.time(t_emb)[:, :, None]
        return self.second(h) + self.skip(self.dropout(x))


class AttentionLevel(nn.Module):
    """Residual block → attention → residual block, then a 1×1 resampling conv (or none)."""

    def __init__(
        self, c_in: int, c_out: int, time_dim: int, cfg: AttentionUNetConfig, resample: nn.Module
    ):
        super().__init__()
        self.block1 = DropoutResidualBlock(c_in, c_out, time_dim, cfg)
        self.attention = AttentionBlock(c_out, cfg.heads, cfg.n_groups)
        self.block2 = DropoutResidualBlock(c_out, c_out, time_dim, cfg)
        self.resample = resample

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, c_in, T] -> (resampled [B, c_out, T], skip [B, c_out, T])."""
        h = self.block2(self.attention(self.block1(x, t_emb)), t_emb)
        return self.resample(h), h


class AttentionUNet(nn.Module):
    """x_t [B, T, W], t [B] -> predicted x0 [B, T, W]."""

    def __init__(self, width: int, cfg: AttentionUNetConfig):
        super().__init__()
        dims = [width, *(cfg.dim * m for m in cfg.dim_mults)]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.time_mlp = nn.Sequential(
            SinusoidalEmbedding(cfg.dim),
            nn.Linear(cfg.dim, cfg.dim * 4),
            nn.Mish(),
            nn.Linear(cfg.dim * 4, cfg.dim),
        )
        last = len(pairs) - 1
        self.downs = nn.ModuleList(
            AttentionLevel(
                c_in, c_out, cfg.dim, cfg, _one_by_one(c_out) if i < last else nn.Identity()
            )
            for i, (c_in, c_out) in enumerate(pairs)
        )
        mid = dims[-1]
        self.mid1 = DropoutResidualBlock(mid, mid, cfg.dim, cfg)
        self.mid_attention = AttentionBlock(mid, cfg.mid_heads, cfg.n_groups)
        self.mid2 = DropoutResidualBlock(mid, mid, cfg.dim, cfg)
        self.ups = nn.ModuleList(
            AttentionLevel(c_out * 2, c_in, cfg.dim, cfg, nn.ConvTranspose1d(c_in, c_in, 1))
            for c_in, c_out in reversed(pairs[1:])
        )
        self.final = nn.Sequential(
            PaddedConvBlock(cfg.dim, cfg.dim, 3, cfg.n_groups, zero="conv"),
            nn.Conv1d(cfg.dim, width, 1),
        )

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, channels: slice | None = None
    ) -> torch.Tensor:
        """x [B, T, W], t [B] int64 -> [B, T, W], or only the output ``channels`` [B, T, len]
        (``clad.diffusion.unet.output``)."""
        h = x.transpose(1, 2)
        t_emb = self.time_mlp(t)
        skips = []
        for level in self.downs:
            h, skip = level(h, t_emb)
            skips.append(skip)
        h = self.mid2(self.mid_attention(self.mid1(h, t_emb)), t_emb)
        for level in self.ups:  # the shallowest skip goes unused, as in diffuser
            h, _ = level(torch.cat([h, skips.pop()], dim=1), t_emb)
        return output(self.final, h, channels).transpose(1, 2)


def _one_by_one(channels: int) -> nn.Module:
    return nn.Conv1d(channels, channels, 1)
