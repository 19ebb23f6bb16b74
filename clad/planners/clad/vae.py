"""The VAE that learns the latent constraints of start and goal states (stage 1).

Its input is ``x = o ⊕ N`` (or ``o`` / ``N`` alone for the ablations), scaled per dimension to
[0, 1] with the store's train-split min-max (the BCE reconstruction needs inputs in [0, 1]). The
statistics live in buffers, so a checkpoint's VAE scales raw features by itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from clad.data.meta import Normalization
from clad.planners.clad.options import VAEConfig


@dataclass
class VAEOutput:
    loss: torch.Tensor  # scalar: BCE (summed over dims) + kl_weight * KL, mean over inputs
    reconstruction: torch.Tensor
    kl: torch.Tensor
    mean: torch.Tensor  # [B, 2, latent]
    log_var: torch.Tensor


def vae_input_dim(cfg: VAEConfig, obs_dim: int, text_dim: int) -> int:
    return {"both": obs_dim + text_dim, "visual": obs_dim, "language": text_dim}[cfg.inputs]


class VAE(nn.Module):
    """MLP encoder / decoder with one hidden layer each."""

    shift: torch.Tensor  # [D_in] buffers: the train split's min and 1 / (max - min)
    scale: torch.Tensor

    def __init__(self, cfg: VAEConfig, obs_dim: int, text_dim: int):
        super().__init__()
        self.cfg = cfg
        dim = vae_input_dim(cfg, obs_dim, text_dim)
        self.encoder = nn.Sequential(nn.Linear(dim, cfg.hidden), nn.ReLU())
        self.to_mean = nn.Linear(cfg.hidden, cfg.latent)
        self.to_log_var = nn.Linear(cfg.hidden, cfg.latent)
        self.decoder = nn.Sequential(
            nn.Linear(cfg.latent, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, dim)
        )
        # identity scaling until set_normalization is called with the store's statistics
        self.register_buffer("shift", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    def set_normalization(self, norm: Normalization) -> None:
        low = _select(self.cfg, norm.obs_min, norm.text_min)
        high = _select(self.cfg, norm.obs_max, norm.text_max)
        span = high - low
        self.shift.copy_(low)
        # a dimension constant on the train split says nothing: it maps to 0 whatever its value,
        # where 1 / 1e-6 would push a rounding-size difference at test time to 0 or 1
        self.scale.copy_(torch.where(span > 1e-6, 1.0 / span.clamp(min=1e-6), 0.0))

    def inputs(self, obs: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """obs [B, 2, O], text [B, 2, Dt] -> x [B, 2, D_in] in [0, 1]."""
        x = _select(self.cfg, obs, text)
        return ((x - self.shift) * self.scale).clamp(0.0, 1.0)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [..., D_in] -> (mean, log_var) [..., latent]."""
        h = self.encoder(x)
        return self.to_mean(h), self.to_log_var(h)

    def latents(
        self, obs: torch.Tensor, text: torch.Tensor, sample: bool, generator=None
    ) -> torch.Tensor:
        """z_s, z_g [B, 2, latent]: reparameterised draws (training) or the means (test)."""
        mean, log_var = self.encode(self.inputs(obs, text))
        if not sample:
            return mean
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + (0.5 * log_var).exp() * eps

    def forward(self, obs: torch.Tensor, text: torch.Tensor) -> VAEOutput:
        """obs [B, 2, O], text [B, 2, Dt] -> the stage-1 loss over the 2B states."""
        x = self.inputs(obs, text)
        mean, log_var = self.encode(x)
        z = mean + (0.5 * log_var).exp() * torch.randn_like(mean)
        logits = self.decoder(z)
        bce = F.binary_cross_entropy_with_logits(logits, x, reduction="none").sum(-1).mean()
        kl = (-0.5 * (1 + log_var - mean.pow(2) - log_var.exp()).sum(-1)).mean()
        return VAEOutput(bce + self.cfg.kl_weight * kl, bce.detach(), kl.detach(), mean, log_var)


def _select(cfg: VAEConfig, obs: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    if cfg.inputs == "visual":
        return obs
    if cfg.inputs == "language":
        return text
    return torch.cat([obs, text], dim=-1)
