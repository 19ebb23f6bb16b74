"""CLAD's composition: the plan layout and projection, the weighted loss, sampling, sizes."""

from __future__ import annotations

import pytest
import torch

from clad.config import DataDims, build_config
from clad.diffusion.layout import PlanLayout
from clad.planners.base import parameter_count
from clad.planners.clad.model import CLAD

C, A, OBS, DT = 3, 7, 12, 6


def _batch(horizon: int, b: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, 2, OBS, generator=g),
        torch.randn(b, 2, DT, generator=g),
        torch.randint(0, C, (b,), generator=g),
        torch.randint(0, A, (b, horizon), generator=g),
    )


def _model(horizon: int, name: str = "tiny") -> CLAD:
    torch.manual_seed(0)
    return CLAD(build_config(name).model, DataDims(C, A, OBS, DT, horizon))


def test_pack_puts_each_block_in_its_place():
    layout = PlanLayout(C, A, OBS)
    obs, _, task, actions = _batch(4)
    x0 = layout.pack(obs, task, actions)
    assert x0.shape == (5, 4, C + A + OBS)
    assert torch.equal(x0[..., layout.task].argmax(-1), task[:, None].expand(5, 4))
    assert torch.equal(layout.action_scores(x0).argmax(-1), actions)
    assert torch.equal(x0[:, 0, layout.obs], obs[:, 0])
    assert torch.equal(x0[:, -1, layout.obs], obs[:, 1])
    assert not x0[:, 1:-1, layout.obs].any()


def test_projection_overwrites_obs_and_task_blocks_only():
    layout = PlanLayout(C, A, OBS)
    obs, _, task, actions = _batch(5)
    noisy = torch.randn(5, 5, layout.width)
    projected = layout.project(noisy, layout.condition(obs, task, 5))
    x0 = layout.pack(obs, task, actions)
    assert torch.equal(projected[..., layout.task], x0[..., layout.task])
    assert torch.equal(projected[..., layout.obs], x0[..., layout.obs])
    assert torch.equal(projected[..., layout.action], noisy[..., layout.action])


def test_loss_weights():
    weights = PlanLayout(C, A, OBS).action_weights(4, 10.0)
    layout = PlanLayout(C, A, OBS)
    assert weights.shape == (4, C + A + OBS)
    assert (weights[[0, -1]][:, layout.action] == 10).all()
    assert (weights[1:-1] == 1).all()
    assert (weights[:, layout.task] == 1).all() and (weights[:, layout.obs] == 1).all()


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_loss_of_a_zero_network_is_the_weighted_one_hot_mass(horizon):
    model = _model(horizon)
    final = model.unet.final[-1]
    torch.nn.init.zeros_(final.weight)
    torch.nn.init.zeros_(final.bias)
    out = model(*_batch(horizon))
    # prediction = the condition with a zero action block: each row misses one one-hot 1,
    # weighted x10 on the first and last rows; the projected blocks contribute nothing
    assert out.loss.item() == pytest.approx(10 + 10 + (horizon - 2))
    assert out.action_error.item() == pytest.approx(horizon)


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
@pytest.mark.parametrize("name", ["tiny", "pdpp"])
def test_shapes_for_every_horizon(horizon, name):
    cfg = build_config(name).model
    if name == "pdpp":  # PDPP's architecture at a test size
        cfg = type(cfg)(unet=type(cfg.unet)(dim=16, n_groups=8, updown_kernel=2),
                        diffusion=build_config("tiny").model.diffusion)  # fmt: skip
    model = CLAD(cfg, DataDims(C, A, OBS, DT, horizon), constraint=name != "pdpp")
    assert (model.vae is None) == (name == "pdpp")
    obs, text, task, actions = _batch(horizon)
    model(obs, text, task, actions).loss.backward()
    for sampler in ("ddim", "ddpm"):
        plan = model.sample(obs, text, task, sampler=sampler, steps=3)
        assert plan.actions.shape == (5, horizon) and plan.actions.dtype == torch.int64
        assert plan.action_scores.shape == (5, horizon, A)
        assert torch.equal(plan.actions, plan.action_scores.argmax(-1))


def test_sampling_is_seeded_and_frozen_vae_gets_no_gradient():
    model = _model(4)
    model.freeze_vae()
    model.train()
    assert not model.vae.training
    obs, text, task, actions = _batch(4)
    model(obs, text, task, actions).loss.backward()
    assert all(p.grad is None for p in model.vae.parameters())
    assert model.constraint.net[0].weight.grad is not None

    def plan(seed):
        return model.sample(obs, text, task, generator=torch.Generator().manual_seed(seed))

    torch.testing.assert_close(plan(3).action_scores, plan(3).action_scores)
    assert not torch.equal(plan(3).action_scores, plan(4).action_scores)


def test_paper_preset_sizes_on_crosstask():
    with torch.device("meta"):
        model = CLAD(build_config("paper").model, DataDims(18, 105, 1536, 512, 3))
    diffusion = parameter_count(model.unet) + parameter_count(model.constraint)
    assert parameter_count(model.constraint) / 1e6 == pytest.approx(4.7, abs=0.05)
    assert parameter_count(model.vae) / 1e6 == pytest.approx(2.30, abs=0.01)
    # the paper reports 165.6 M for the diffusion model; the issue asks for 3 %
    assert diffusion / 1e6 == pytest.approx(165.6, rel=0.03)
    assert diffusion / 1e6 == pytest.approx(165.1 - 105 * 512 / 1e6, abs=0.05)


@pytest.mark.parametrize(("inputs", "label"), [("visual", "CLAD (visual-only VAE)"),
                                               ("language", "CLAD (language-only VAE)")])  # fmt: skip
def test_ablations_read_only_their_inputs(inputs, label):
    from dataclasses import replace

    from clad.planners.clad.planner import CladPlanner

    config = build_config("tiny")
    cfg = replace(config.model, vae=replace(config.model.vae, inputs=inputs))
    torch.manual_seed(0)
    model = CLAD(cfg, DataDims(C, A, OBS, DT, 3)).eval()
    obs, text, _, _ = _batch(3)
    code = model.constraint_code(obs, text, sample=False)
    changed = (obs + 1, text) if inputs == "language" else (obs, text + 1)  # the ignored input
    assert torch.equal(model.constraint_code(*changed, sample=False), code)
    assert CladPlanner(replace(config, model=cfg), DataDims(C, A, OBS, DT, 3)).label == label
