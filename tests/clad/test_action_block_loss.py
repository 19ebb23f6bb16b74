"""Training computes only the plan's action block: the U-Nets' ``channels`` output and the loss on
that block are the full prediction's, projected, to float32 rounding (values and gradients)."""

from __future__ import annotations

import pytest
import torch

from clad.config import UNetConfig
from clad.diffusion.engine import weighted_loss
from clad.diffusion.layout import PlanLayout
from clad.diffusion.unet import TemporalUNet
from clad.planners.actiondiffusion.net import AttentionUNet
from clad.planners.actiondiffusion.options import AttentionUNetConfig

LAYOUT = PlanLayout(n_tasks=3, n_actions=7, obs_dim=20)  # W = 30


def _nets() -> list[torch.nn.Module]:
    torch.manual_seed(0)
    unet = TemporalUNet(LAYOUT.width, UNetConfig(dim=16, dim_mults=(1, 2), n_groups=8))
    attention = AttentionUNet(
        LAYOUT.width, AttentionUNetConfig(dim=16, dim_mults=(1, 2), n_groups=8)
    )
    for net in (unet, attention):  # no zero-initialised block: every gradient path is live
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.05 * torch.randn_like(p))
    return [unet, attention.eval()]


def _batch(horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(horizon)
    obs = torch.randn(5, 2, LAYOUT.obs_dim, generator=generator)
    task = torch.randint(0, LAYOUT.n_tasks, (5,), generator=generator)
    actions = torch.randint(0, LAYOUT.n_actions, (5, horizon), generator=generator)
    return LAYOUT.pack(obs, task, actions), LAYOUT.condition(obs, task, horizon), obs


@pytest.mark.parametrize("horizon", [3, 5])
@pytest.mark.parametrize("net", _nets(), ids=["unet", "attention_unet"])
def test_the_action_block_loss_is_the_projected_plan_s(net, horizon):
    x0, condition, _ = _batch(horizon)
    x_t = x0 + torch.randn(x0.shape, generator=torch.Generator().manual_seed(9))
    t = torch.tensor([0, 3, 7, 11, 19])
    weights = LAYOUT.action_weights(horizon, 10.0)

    full = LAYOUT.project(net(x_t, t), condition)  # the whole plan, then its fixed blocks written
    before = ((full - x0) ** 2 * weights).sum(dim=(1, 2)).mean()
    before_grads = torch.autograd.grad(before, list(net.parameters()), allow_unused=True)

    actions = net(x_t, t, channels=LAYOUT.action)
    assert actions.shape == (5, horizon, LAYOUT.n_actions)
    torch.testing.assert_close(actions, full[..., LAYOUT.action])
    after = weighted_loss(actions, x0, weights, LAYOUT)
    torch.testing.assert_close(after.loss, before)
    after_grads = torch.autograd.grad(after.loss, list(net.parameters()), allow_unused=True)
    for a, b in zip(before_grads, after_grads, strict=True):
        if a is None or b is None:
            assert a is None and b is None
        else:
            # float32 sums in another order: within 1e-5 of the gradient's own scale
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5 * float(a.abs().max()))
    # the parameters of the dropped output channels get an exact zero, as before
    final = net.final[1]
    dropped = torch.ones(LAYOUT.width, dtype=torch.bool)
    dropped[LAYOUT.action] = False
    index = [i for i, p in enumerate(net.parameters()) if p is final.weight][0]
    assert not after_grads[index][dropped].any()
    assert not before_grads[index][dropped].any()


def test_the_noised_plan_is_bitwise_the_projected_noised_plan():
    from clad.diffusion.engine import noised
    from clad.diffusion.schedule import NoiseSchedule

    x0, condition, _ = _batch(4)
    schedule, t = NoiseSchedule(200), torch.tensor([0, 50, 100, 150, 199])
    torch.manual_seed(5)
    before = LAYOUT.project(schedule.add_noise(x0, torch.randn_like(x0), t), condition)
    torch.manual_seed(5)
    assert torch.equal(noised(schedule, x0, t, condition, LAYOUT), before)
