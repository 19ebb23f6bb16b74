"""The noise schedule and the DDPM / DDIM update rules, with no network inside.

The denoiser predicts x0 (not the noise), so both samplers take a predicted x0 and the current
x_t and return x_{t'}: DDPM draws from the posterior q(x_{t-1} | x_t, x0); DDIM (eta = 0) moves
deterministically along the implied noise. Timestep indices run 0..N-1 (index n is the n+1-th
noising step).
"""

from __future__ import annotations

import math
from typing import Literal

import torch

from clad.config import DdimSpacing
from clad.diffusion.seeds import Generators, randn


def cosine_betas(n_steps: int, s: float = 0.008) -> torch.Tensor:
    """The cosine schedule as the temporal-U-Net planners (diffuser, PDPP) compute it.

    Their grid is ``linspace(0, N + 1, N + 1)`` rather than Nichol & Dhariwal's ``0..N``; we keep
    it so our N = 200 schedule equals theirs. Returns float64 [N], clipped to 0.999.
    """
    steps = n_steps + 1
    # on the CPU whatever device is the default (the dry run builds planners under the meta
    # device; after some libraries' loaders a meta default met a CPU tensor here)
    x = torch.linspace(0, steps, steps, dtype=torch.float64, device="cpu")
    alphas_cumprod = torch.cos(((x / steps) + s) / (1 + s) * math.pi * 0.5) ** 2
    alphas_cumprod = alphas_cumprod / alphas_cumprod[0]
    betas = 1 - (alphas_cumprod[1:] / alphas_cumprod[:-1])
    return betas.clamp(0, 0.999)


class NoiseSchedule:
    """Cosine-β DDPM schedule: ``add_noise``, ``ddpm_step``, ``ddim_step``, ``timesteps``."""

    def __init__(self, n_steps: int, cosine_s: float = 0.008):
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}")
        self.n_steps = n_steps
        self.betas = cosine_betas(n_steps, cosine_s)
        alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(alphas, dim=0)
        one = torch.ones(1, dtype=torch.float64, device=self.alphas_cumprod.device)
        prev = torch.cat([one, self.alphas_cumprod[:-1]])
        self.alphas_cumprod_prev = prev
        # posterior q(x_{t-1} | x_t, x0) = N(coef_x0 * x0 + coef_xt * x_t, variance)
        self.posterior_variance = self.betas * (1 - prev) / (1 - self.alphas_cumprod)
        self.posterior_log_variance = torch.log(self.posterior_variance.clamp(min=1e-20))
        self.posterior_coef_x0 = self.betas * prev.sqrt() / (1 - self.alphas_cumprod)
        self.posterior_coef_xt = (1 - prev) * alphas.sqrt() / (1 - self.alphas_cumprod)
        # alphas_cumprod per (device, dtype) of add_noise's input: copied there once, since a
        # copy from the CPU every training step waits for the GPU
        self._alphas_cumprod_as: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x0): x0, noise [B, ...], t [B] int64 -> x_t [B, ...]."""
        key = (x0.device, x0.dtype)
        if key not in self._alphas_cumprod_as:
            self._alphas_cumprod_as[key] = self.alphas_cumprod.to(x0.device, x0.dtype)
        a = self._alphas_cumprod_as[key][t].reshape(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def timesteps(
        self,
        sampler: Literal["ddpm", "ddim"],
        steps: int | None = None,
        spacing: DdimSpacing = "trailing",
    ) -> list[int]:
        """The timestep indices a sampler visits, noisiest first.

        DDPM visits every index N-1..0. DDIM visits ``steps`` indices: "trailing" spaces them
        evenly from N-1, so sampling starts at the noisiest step; "uniform" takes the first
        ``steps`` of 0, c, 2c, ... with c = N // steps (PDPP's and ActionDiffusion's code:
        180, 160, ..., 0 for N = 200), so it starts ``c - 1`` steps below the noisiest.
        """
        if sampler == "ddpm":
            return list(range(self.n_steps - 1, -1, -1))
        if sampler != "ddim":
            raise ValueError(f"unknown sampler {sampler!r}")
        steps = min(steps or self.n_steps, self.n_steps)
        if spacing == "uniform":
            return list(range(0, self.n_steps, self.n_steps // steps))[:steps][::-1]
        if spacing != "trailing":
            raise ValueError(f"unknown DDIM spacing {spacing!r}")
        ratio = self.n_steps / steps
        return [round(self.n_steps - i * ratio) - 1 for i in range(steps)]

    def ddpm_step(
        self,
        x0_pred: torch.Tensor,
        x_t: torch.Tensor,
        t: int,
        generator: Generators = None,
    ) -> torch.Tensor:
        """Ancestral step x_t -> x_{t-1}, drawn from the posterior (no noise at t = 0)."""
        mean = self.posterior_coef_x0[t] * x0_pred + self.posterior_coef_xt[t] * x_t
        if t == 0:
            return mean.to(x_t.dtype)
        noise = randn(tuple(x_t.shape), generator, x_t.device, x_t.dtype)
        std = math.exp(0.5 * float(self.posterior_log_variance[t]))
        return (mean + std * noise).to(x_t.dtype)

    def ddim_step(
        self, x0_pred: torch.Tensor, x_t: torch.Tensor, t: int, t_prev: int
    ) -> torch.Tensor:
        """Deterministic (eta = 0) step x_t -> x_{t_prev}; t_prev = -1 returns x0_pred."""
        a_t = float(self.alphas_cumprod[t])
        a_prev = float(self.alphas_cumprod[t_prev]) if t_prev >= 0 else 1.0
        eps = (x_t - math.sqrt(a_t) * x0_pred) / math.sqrt(1 - a_t)
        return math.sqrt(a_prev) * x0_pred + math.sqrt(1 - a_prev) * eps
