"""GroupNorm then Mish by hand on a CPU: torch's function, to float32 rounding, and its gradient."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from clad.diffusion.norm_mish import _GroupNormMish, group_norm_mish


def _norm(channels: int, groups: int, shift: float = 0.0) -> nn.GroupNorm:
    norm = nn.GroupNorm(groups, channels)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        norm.weight.copy_(1 + 0.3 * torch.randn(channels, generator=generator))
        norm.bias.copy_(shift + 0.3 * torch.randn(channels, generator=generator))
    return norm


@pytest.mark.parametrize(("shape", "groups"), [((4, 8, 3), 4), ((3, 6, 2), 3), ((2, 4, 6), 1)])
def test_its_gradient_is_the_function_s_in_float64(shape, groups):
    generator = torch.Generator().manual_seed(1)
    x = torch.randn(*shape, dtype=torch.float64, generator=generator, requires_grad=True)
    w = (1 + 0.3 * torch.randn(shape[1], dtype=torch.float64, generator=generator)).requires_grad_()
    b = (0.3 * torch.randn(shape[1], dtype=torch.float64, generator=generator)).requires_grad_()
    assert torch.autograd.gradcheck(lambda *a: _GroupNormMish.apply(*a, groups, 1e-5), (x, w, b))


@pytest.mark.parametrize("shift", [0.0, 25.0, -30.0])  # z around 0, past the exp's clamp, far below
def test_it_is_torch_s_group_norm_then_mish_to_float32_rounding(shift):
    norm = _norm(64, 32, shift)
    x = torch.randn(16, 64, 3, generator=torch.Generator().manual_seed(2), requires_grad=True)
    grad = torch.randn(16, 64, 3, generator=torch.Generator().manual_seed(3))
    ours, theirs = group_norm_mish(x, norm), F.mish(norm(x))
    torch.testing.assert_close(ours, theirs, rtol=2e-6, atol=2e-6)
    params = (x, norm.weight, norm.bias)
    for a, b in zip(
        torch.autograd.grad(ours, params, grad),
        torch.autograd.grad(theirs, params, grad),
        strict=True,
    ):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_without_a_graph_it_gives_the_same_values_and_records_nothing():
    norm = _norm(32, 8)
    x = torch.randn(8, 32, 4, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        plain = group_norm_mish(x, norm)
    assert plain.grad_fn is None
    assert torch.equal(plain, group_norm_mish(x, norm).detach())


def test_another_dtype_runs_torch_s_kernels():
    norm = _norm(16, 4).to(torch.bfloat16)
    x = torch.randn(4, 16, 3).to(torch.bfloat16)
    assert torch.equal(group_norm_mish(x, norm), F.mish(norm(x)))
