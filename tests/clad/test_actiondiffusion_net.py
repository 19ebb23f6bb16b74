"""ActionDiffusion's attention U-Net: its size at CrossTask sizes, shapes, what starts at zero."""

from __future__ import annotations

import pytest
import torch

from clad.config import UNetConfig
from clad.diffusion.unet import TemporalUNet
from clad.planners.actiondiffusion.net import AttentionBlock, AttentionUNet, AttentionUNetConfig

CROSSTASK_WIDTH = 18 + 105 + 1536  # C + A + O
TINY = AttentionUNetConfig(dim=32, dim_mults=(1, 2), n_groups=8)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_count_at_crosstask_sizes():
    with torch.device("meta"):  # 270 M parameters, no memory
        attention = AttentionUNet(CROSSTASK_WIDTH, AttentionUNetConfig())
        plain = TemporalUNet(CROSSTASK_WIDTH, UNetConfig())
    # ActionDiffusion's code: 270.6 M with attention, 160.4 M without; both include an unused
    # 105 x 512 label embedding (0.05 M) that is left out here
    assert _count(attention) == pytest.approx(270.6e6 - 105 * 512, rel=1e-3)
    assert _count(plain) == pytest.approx(160.4e6 - 105 * 512, rel=1e-3)
    with torch.device("meta"):
        niv = AttentionUNet(5 + 48 + 1536, AttentionUNetConfig(dim=256, dim_mults=(1, 2, 4, 8)))
    assert _count(niv) > _count(attention) / 2  # four levels at 256: the NIV width


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_shapes_for_every_horizon(horizon):
    torch.manual_seed(0)
    net = AttentionUNet(40, TINY).eval()
    out = net(torch.randn(2, horizon, 40), torch.tensor([0, 7]))
    assert out.shape == (2, horizon, 40)
    assert torch.isfinite(out).all()


def test_attention_starts_as_the_identity_and_learns():
    torch.manual_seed(0)
    block = AttentionBlock(16, heads=4, n_groups=8)
    x = torch.randn(3, 16, 4)
    assert torch.equal(block(x), x)  # the zero-initialised output block adds nothing
    block(x).sum().backward()
    assert block.out.conv.weight.grad is not None


def test_dropout_on_the_skip_path_only_in_training():
    torch.manual_seed(0)
    net = AttentionUNet(40, TINY)
    x, t = torch.randn(2, 3, 40), torch.tensor([1, 2])
    with torch.no_grad():
        for p in net.parameters():  # give the zero-initialised parts weights
            p.add_(0.01 * torch.randn_like(p))
        net.train()
        a, b = net(x, t), net(x, t)
        net.eval()
        c, d = net(x, t), net(x, t)
    assert not torch.equal(a, b)
    assert torch.equal(c, d)


@pytest.mark.parametrize("p", [0.0, 0.25, 0.5])
def test_its_dropout_is_nn_dropout_s_function(p):
    """Kept with probability 1 - p, scaled by 1 / (1 - p), the identity in eval mode."""
    from clad.planners.actiondiffusion.net import Dropout

    drop, x = Dropout(p), torch.full((200, 500), 3.0)
    torch.manual_seed(1)
    out = drop(x)
    kept = out != 0
    assert torch.allclose(out[kept], torch.tensor(3.0 / (1.0 - p)))
    assert abs(kept.float().mean().item() - (1.0 - p)) < 0.01  # 100,000 draws: sd 0.0016
    torch.manual_seed(1)
    assert torch.equal(drop(x), out)  # the global generator, as nn.Dropout's
    assert torch.equal(drop.eval()(x), x)
    assert not Dropout(1.0)(x).any()
