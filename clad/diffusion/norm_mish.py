"""GroupNorm then Mish, the U-Nets' normalisation and activation, as one autograd node on a CPU.

Over a plan's few positions torch's CPU kernels for the two are the U-Net's slowest per element
(a GroupNorm backward of 64 x 64 x 3 values takes ~120 us, a tensor add ~2 us). Written with
plain tensor ops and their derivatives by hand, the pair computes the same function to float32
rounding at 1.5-2.4x the speed (forward and backward); on a GPU, in another dtype or under
autocast, torch's kernels run. Figures: docs/benchmarks.md#the-training-step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

# exp(x) for x above this overflows the Mish formula's n^2; tanh(softplus(x)) is 1.0 in
# float32 long before it (from x ~ 9), so the clamp changes no value
_EXP_LIMIT = 20.0


def group_norm_mish(x: torch.Tensor, norm: nn.GroupNorm) -> torch.Tensor:
    """x [B, C, L] -> mish(norm(x)) [B, C, L]."""
    if (
        x.device.type != "cpu"
        or x.dtype != torch.float32
        or torch.is_autocast_enabled("cpu")
        or not norm.affine
    ):
        return F.mish(norm(x))
    args = (x, norm.weight, norm.bias, norm.num_groups, norm.eps)
    if torch.is_grad_enabled() and any(t.requires_grad for t in args[:3]):
        return _GroupNormMish.apply(*args)
    return _forward(*args).y  # no graph: the slope is not taken


@dataclass
class _Forward:
    y: torch.Tensor  # [B, C, L]
    x_hat: torch.Tensor  # [B, C, L], normalised
    rstd: torch.Tensor  # [B * groups, 1]
    slope: torch.Tensor | None  # dy/dz [B, C, L]


def _forward(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, groups: int, eps: float,
    slope: bool = False,
) -> _Forward:  # fmt: skip
    """y = z tanh(softplus(z)), z = w x_hat + b, x_hat = x normalised per (sample, group).

    tanh(softplus(z)) = n / (n + 2) with n = e (e + 2), e = exp(z): one exp instead of three
    transcendental calls; dy/dz = n / (n + 2) + 4 z e (e + 1) / (n + 2)^2 from the same e, n.
    """
    B, C, L = x.shape
    flat = x.reshape(B * groups, -1)  # a row per (sample, group)
    centred = flat - _row_mean(flat)
    rstd = torch.rsqrt(_row_mean(centred.square()) + eps)
    x_hat = (centred * rstd).view(B, C, L)
    z = torch.addcmul(bias[:, None], x_hat, weight[:, None])
    e = torch.exp(z.clamp(max=_EXP_LIMIT))
    n = e * (e + 2)
    n_plus_2 = n + 2
    tanh_sp = n / n_plus_2
    dy_dz = torch.addcdiv(tanh_sp, z * e * (e + 1), n_plus_2.square(), value=4.0) if slope else None
    return _Forward(z * tanh_sp, x_hat, rstd, dy_dz)


class _GroupNormMish(torch.autograd.Function):
    """``_forward`` and its derivatives by hand, one node of the graph."""

    @staticmethod
    def forward(
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, groups: int, eps: float
    ) -> torch.Tensor:
        out = _forward(x, weight, bias, groups, eps, slope=True)
        ctx.save_for_backward(out.x_hat, out.rstd, weight, out.slope)
        ctx.groups = groups
        return out.y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x_hat, rstd, weight, slope = ctx.saved_tensors
        B, C, L = x_hat.shape
        grad_z = grad * slope
        grad_weight = _channel_sum(grad_z * x_hat)
        grad_bias = _channel_sum(grad_z)
        g = (grad_z * weight[:, None]).reshape(B * ctx.groups, -1)  # d loss / d x_hat, by row
        h = x_hat.reshape(B * ctx.groups, -1)
        # the normalisation's backward: rstd (g - mean(g) - x_hat mean(g x_hat)), per row
        grad_x = (g - _row_mean(g) - h * _row_mean(g * h)) * rstd
        return grad_x.view(B, C, L), grad_weight, grad_bias, None, None


# torch's CPU reductions over a few values a row, or over two non-adjacent dimensions, cost
# 3-8x a matrix product or two one-dimension sums of the same tensor: the rows' means are one
def _row_mean(t: torch.Tensor) -> torch.Tensor:
    """t [R, n] -> its rows' means [R, 1]."""
    return t @ t.new_full((t.shape[1], 1), 1.0 / t.shape[1])


def _channel_sum(t: torch.Tensor) -> torch.Tensor:
    """t [B, C, L] -> its sum over B and L [C]."""
    return t.sum(dim=0).sum(dim=1)
