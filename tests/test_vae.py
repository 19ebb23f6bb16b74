"""The VAE: input scaling to [0, 1], ablation inputs, loss terms, latents, paper size."""

from __future__ import annotations

import pytest
import torch
from train_helpers import one_thread  # noqa: F401 (autouse fixture)

from clad.config import VAEConfig, preset
from clad.vae import VAE, Normalization, vae_input_dim

OBS, DT = 12, 6


def _norm() -> Normalization:
    return Normalization(
        obs_min=torch.full((OBS,), -2.0), obs_max=torch.full((OBS,), 2.0),
        text_min=torch.zeros(DT), text_max=torch.full((DT,), 4.0),
    )  # fmt: skip


def test_inputs_are_scaled_by_the_store_statistics_and_clipped():
    vae = VAE(VAEConfig(hidden=16, latent=4), OBS, DT)
    vae.set_normalization(_norm())
    obs = torch.zeros(3, 2, OBS)
    obs[0, 0, 0] = 5.0  # above the train max: clipped to 1
    text = torch.full((3, 2, DT), 1.0)
    x = vae.inputs(obs, text)
    assert x.shape == (3, 2, OBS + DT)
    assert x[1, 0, 0].item() == pytest.approx(0.5)
    assert x[0, 0, 0].item() == 1.0
    assert x[1, 0, OBS].item() == pytest.approx(0.25)


@pytest.mark.parametrize(("inputs", "dim"), [("both", OBS + DT), ("visual", OBS), ("language", DT)])
def test_ablation_inputs(inputs, dim):
    cfg = VAEConfig(inputs=inputs, hidden=16, latent=4)
    vae = VAE(cfg, OBS, DT)
    vae.set_normalization(_norm())
    assert vae_input_dim(cfg, OBS, DT) == dim
    assert vae.inputs(torch.zeros(2, 2, OBS), torch.zeros(2, 2, DT)).shape == (2, 2, dim)
    out = vae(torch.randn(5, 2, OBS), torch.randn(5, 2, DT))
    assert out.mean.shape == (5, 2, 4)
    assert out.loss.ndim == 0 and out.kl.item() >= 0
    out.loss.backward()


def test_latents_mean_at_test_and_draws_in_training():
    vae = VAE(VAEConfig(hidden=16, latent=4), OBS, DT)
    obs, text = torch.randn(3, 2, OBS), torch.randn(3, 2, DT)
    mean = vae.latents(obs, text, sample=False)
    torch.testing.assert_close(mean, vae.latents(obs, text, sample=False))
    assert not torch.allclose(mean, vae.latents(obs, text, sample=True))


def test_a_few_steps_lower_the_loss():
    torch.manual_seed(0)
    vae = VAE(VAEConfig(hidden=32, latent=4), OBS, DT)
    vae.set_normalization(_norm())
    obs, text = torch.rand(64, 2, OBS) * 4 - 2, torch.rand(64, 2, DT) * 4
    opt = torch.optim.Adam(vae.parameters(), lr=1e-2)
    first = vae(obs, text).loss.item()
    for _ in range(30):
        opt.zero_grad()
        vae(obs, text).loss.backward()
        opt.step()
    assert vae(obs, text).loss.item() < first


def test_paper_size_at_input_2048():
    with torch.device("meta"):
        vae = VAE(preset("paper").model.vae, 1536, 512)
    assert sum(p.numel() for p in vae.parameters()) / 1e6 == pytest.approx(2.30, abs=0.01)
