"""The VAE: input scaling to [0, 1], ablation inputs, loss terms, latents, paper size."""

from __future__ import annotations

import pytest
import torch

from clad.config import build_config
from clad.data.meta import Normalization
from clad.planners.clad.options import VAEConfig
from clad.planners.clad.vae import VAE, vae_input_dim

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


def test_a_dimension_constant_on_the_train_split_maps_to_zero():
    norm = _norm()
    norm.obs_min[1] = norm.obs_max[1] = 0.3  # e.g. a ReLU feature that never fired in train
    vae = VAE(VAEConfig(hidden=16, latent=4), OBS, DT)
    vae.set_normalization(norm)
    obs = torch.zeros(3, 2, OBS)
    obs[:, :, 1] = torch.tensor([0.3, 0.3 + 1e-5, 0.3 - 1e-5])[:, None]
    x = vae.inputs(obs, torch.zeros(3, 2, DT))
    assert torch.equal(x[:, :, 1], torch.zeros(3, 2))  # not blown up to 1 by a rounding error
    assert x[0, 0, 0].item() == pytest.approx(0.5)  # the other dimensions scale as before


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
        vae = VAE(build_config("paper").model.vae, 1536, 512)
    assert sum(p.numel() for p in vae.parameters()) / 1e6 == pytest.approx(2.30, abs=0.01)


def test_small_preset_draws_name_the_state_after_a_short_stage():
    """The constraint only helps when the *reparameterised* z of training identifies the state.

    Simulated-like data: 40 states, a text that is the state's look plus noise, frames that are
    mostly noise. With KL weight 1, 150 steps left the draws right ~15 % of the time.
    """
    g = torch.Generator().manual_seed(0)

    def unit(*shape):
        return torch.nn.functional.normalize(torch.randn(*shape, generator=g), dim=-1)

    n_states, obs_dim, text_dim, n = 40, 1536, 512, 700
    look = unit(n_states, text_dim)
    state = torch.randint(0, n_states, (n, 2), generator=g)
    text = (look + 0.6 * unit(n_states, text_dim))[state]
    obs = look[state].repeat(1, 1, obs_dim // text_dim) + 6 * unit(n, 2, obs_dim)
    small = build_config("small")
    vae = VAE(small.model.vae, obs_dim, text_dim)
    vae.set_normalization(
        Normalization(obs.amin((0, 1)), obs.amax((0, 1)), text.amin((0, 1)), text.amax((0, 1)))
    )
    torch.manual_seed(0)
    opt = torch.optim.AdamW(vae.parameters(), lr=small.train.vae.lr)
    for _ in range(150):  # fewer than any budget the demo or the preset trains
        rows = torch.randint(0, n, (64,), generator=g)
        loss = vae(obs[rows], text[rows]).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        means = vae.latents(obs, text, sample=False).flatten(0, 1)
        draws = vae.latents(obs, text, sample=True).flatten(0, 1)
    labels = state.flatten()
    counts = torch.bincount(labels, minlength=n_states).clamp(min=1)[:, None]
    centroids = torch.zeros(n_states, means.shape[1]).index_add_(0, labels, means) / counts
    accuracy = (torch.cdist(draws, centroids).argmin(1) == labels).float().mean().item()
    assert accuracy > 0.9
