"""The temporal U-Net: shapes for every horizon, zero-initialised blocks, the mid injection,
and the paper / PDPP parameter counts (built on the meta device: no memory, no time)."""

from __future__ import annotations

import pytest
import torch

from clad.config import UNetConfig, build_config
from clad.diffusion.unet import TemporalUNet

SMALL = UNetConfig(dim=16, dim_mults=(1, 2, 4), n_groups=8)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
@pytest.mark.parametrize("updown_kernel", [1, 2])
def test_shapes_for_every_horizon(horizon, updown_kernel):
    cfg = UNetConfig(dim=16, dim_mults=(1, 2, 4), n_groups=8, updown_kernel=updown_kernel)
    net = TemporalUNet(width=29, cfg=cfg)
    x = torch.randn(2, horizon, 29)
    out = net(x, torch.tensor([0, 7]), torch.randn(2, cfg.mid_dim))
    assert out.shape == (2, horizon, 29)


def test_second_conv_of_each_block_starts_at_zero():
    net = TemporalUNet(width=29, cfg=SMALL)
    blocks = [m for m in net.modules() if type(m).__name__ == "ResidualBlock"]
    assert len(blocks) == 3 * 2 + 2 + 2 * 2  # two per level, two mid
    for block in blocks:
        assert not block.second.conv.weight.any()
        assert block.first.conv.weight.any()


def test_constraint_changes_the_output_and_time_matters():
    torch.manual_seed(0)
    net = TemporalUNet(width=29, cfg=SMALL)
    for p in net.parameters():  # leave the zero init so the mid blocks pass the signal on
        if not p.any():
            torch.nn.init.normal_(p, std=0.1)
    x, t = torch.randn(2, 4, 29), torch.tensor([3, 3])
    base = net(x, t)
    assert not torch.allclose(base, net(x, t, torch.randn(2, SMALL.mid_dim)))
    torch.testing.assert_close(base, net(x, t, torch.zeros(2, SMALL.mid_dim)))
    assert not torch.allclose(base, net(x, torch.tensor([50, 50])))


def test_paper_and_pdpp_parameter_counts():
    width = 18 + 105 + 1536  # CrossTask: C + A + O
    with torch.device("meta"):
        paper = TemporalUNet(width, build_config("paper").model.unet)
        pdpp = TemporalUNet(width, build_config("pdpp").model.unet)
    # DESIGN: 160.4 M including ActionDiffusion's unused 105 x 512 label embedding (not built)
    assert (_count(paper) + 105 * 512) / 1e6 == pytest.approx(160.4, abs=0.05)
    assert _count(pdpp) / 1e6 == pytest.approx(41.8, abs=0.05)
