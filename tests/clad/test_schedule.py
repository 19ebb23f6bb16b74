"""The noise schedule alone: pinned cosine values, and samplers driven by an exact x0 oracle."""

from __future__ import annotations

import math

import pytest
import torch

from clad.diffusion.schedule import NoiseSchedule, cosine_betas


def test_cosine_betas_pinned_values():
    betas = cosine_betas(200, 0.008)
    # by hand: grid 0, 201/200, ... over 201 points (diffuser / PDPP's spacing)
    assert betas[0].item() == pytest.approx(2.54972636e-04, rel=1e-6)
    assert betas[1].item() == pytest.approx(3.76404935e-04, rel=1e-6)
    assert betas[100].item() == pytest.approx(1.57766180e-02, rel=1e-6)
    assert betas[198].item() == pytest.approx(7.49984822e-01, rel=1e-6)
    assert betas[199].item() == 0.999  # clipped
    assert cosine_betas(50)[0].item() == pytest.approx(0.00174751, rel=1e-5)


def test_alphas_cumprod_pinned_and_decreasing():
    s = NoiseSchedule(200)
    assert s.alphas_cumprod[0].item() == pytest.approx(9.99745027e-01, rel=1e-7)
    assert s.alphas_cumprod[99].item() == pytest.approx(4.93843590e-01, rel=1e-6)
    assert s.alphas_cumprod[199].item() == pytest.approx(6.07179931e-08, rel=1e-5)
    assert bool((s.alphas_cumprod[1:] < s.alphas_cumprod[:-1]).all())


def test_timesteps():
    s = NoiseSchedule(200)
    assert s.timesteps("ddim", 10) == [199, 179, 159, 139, 119, 99, 79, 59, 39, 19]
    assert s.timesteps("ddpm") == list(range(199, -1, -1))
    assert NoiseSchedule(50).timesteps("ddim", 10) == [49, 44, 39, 34, 29, 24, 19, 14, 9, 4]
    with pytest.raises(ValueError):
        s.timesteps("euler", 10)


def test_uniform_ddim_timesteps_are_the_peers():
    """PDPP's and ActionDiffusion's code: the first ``steps`` of range(0, N, N // steps)."""
    assert NoiseSchedule(200).timesteps("ddim", 10, "uniform") == list(range(180, -1, -20))
    assert NoiseSchedule(50).timesteps("ddim", 10, "uniform") == list(range(45, -1, -5))
    assert NoiseSchedule(25).timesteps("ddim", 10, "uniform") == list(range(18, -1, -2))
    assert NoiseSchedule(200).timesteps("ddim", 10) == list(range(199, 0, -20))  # the default


def test_add_noise_matches_closed_form():
    s = NoiseSchedule(200)
    x0, noise = torch.randn(3, 4, 5), torch.randn(3, 4, 5)
    t = torch.tensor([0, 99, 199])
    out = s.add_noise(x0, noise, t)
    for i, ti in enumerate(t.tolist()):
        a = s.alphas_cumprod[ti].item()
        expected = math.sqrt(a) * x0[i] + math.sqrt(1 - a) * noise[i]
        torch.testing.assert_close(out[i], expected)


def test_ddim_with_exact_x0_lands_on_x0():
    s = NoiseSchedule(200)
    x0 = torch.randn(2, 3, 4)
    x = torch.randn(2, 3, 4)
    steps = s.timesteps("ddim", 10)
    for i, t in enumerate(steps):
        x = s.ddim_step(x0, x, t, steps[i + 1] if i + 1 < len(steps) else -1)
    torch.testing.assert_close(x, x0)


def test_ddim_step_keeps_the_implied_noise():
    s = NoiseSchedule(200)
    x0, eps = torch.randn(2, 3), torch.randn(2, 3)
    x_t = s.add_noise(x0, eps, torch.tensor([150, 150]))
    x_prev = s.ddim_step(x0, x_t, 150, 100)
    torch.testing.assert_close(x_prev, s.add_noise(x0, eps, torch.tensor([100, 100])))


def test_ddpm_with_exact_x0_ends_at_x0_and_is_seeded():
    s = NoiseSchedule(20)

    def run(seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        x0 = torch.ones(2, 3)
        x = torch.randn(2, 3, generator=g)
        for t in s.timesteps("ddpm"):
            x = s.ddpm_step(x0, x, t, g)
        return x

    torch.testing.assert_close(run(0), torch.ones(2, 3))  # t = 0 returns the posterior mean
    assert s.posterior_coef_x0[0].item() == pytest.approx(1.0)
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    x = torch.zeros(2, 3)
    torch.testing.assert_close(s.ddpm_step(x, x, 10, g1), s.ddpm_step(x, x, 10, g2))
    assert not torch.equal(s.ddpm_step(x, x, 10, g1), x)  # noise is added above t = 0
