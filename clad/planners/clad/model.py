"""CLAD: the temporal U-Net, the noise schedule and the latent constraint branch, composed.

The constraint branch (``constraint=True``) is the frozen VAE plus ``f``: the latents of
(o_s ⊕ N_s, o_g ⊕ N_g) go through ``f`` to ``z_c``, which the U-Net adds at its mid block. Without
it the model is PDPP's (``clad.planners.pdpp.planner``). The network predicts x0; the task and obs blocks are projected onto the
condition before the network, after it, and after every sampling step (docs/design.md §5).
"""

from __future__ import annotations

from functools import partial

import torch
from torch import nn

from clad.config import DataDims, Sampler
from clad.diffusion.engine import LossOutput, denoise, noised, weighted_loss
from clad.diffusion.layout import PlanLayout
from clad.diffusion.schedule import NoiseSchedule
from clad.diffusion.seeds import Generators, SeedBatch, expand, randn
from clad.diffusion.unet import TemporalUNet
from clad.planners.base import PlanSample
from clad.planners.clad.options import Model as ModelConfig
from clad.planners.clad.vae import VAE


class ConstraintMLP(nn.Module):
    """f: (z_s ⊕ z_g) [B, 2·latent] -> z_c [B, mid_dim]."""

    def __init__(self, latent: int, hidden: int, out: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2 * latent, hidden), nn.Mish(), nn.Linear(hidden, out))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z [B, 2, latent] -> [B, out]."""
        return self.net(z.flatten(1))


class CLAD(nn.Module):
    loss_weights: torch.Tensor  # [T, W] a buffer: the weights of the model's horizon

    def __init__(self, cfg: ModelConfig, dims: DataDims, constraint: bool = True):
        super().__init__()
        self.cfg = cfg
        self.dims = dims
        self.layout = PlanLayout(dims.n_tasks, dims.n_actions, dims.obs_dim)
        self.unet = TemporalUNet(self.layout.width, cfg.unet)
        self.schedule = NoiseSchedule(cfg.diffusion.n_steps, cfg.diffusion.cosine_s)
        # built once and moved with the model, not rebuilt and copied to the device every step
        weights = self.layout.action_weights(dims.horizon, cfg.diffusion.end_action_weight)
        self.register_buffer("loss_weights", weights, persistent=False)
        self.vae: VAE | None = None
        self.constraint: ConstraintMLP | None = None
        if constraint:
            self.vae = VAE(cfg.vae, dims.obs_dim, dims.text_dim)
            self.constraint = ConstraintMLP(cfg.vae.latent, cfg.constraint_hidden, cfg.unet.mid_dim)

    def freeze_vae(self) -> None:
        """Stage 2 trains everything but the VAE."""
        if self.vae is not None:
            self.vae.requires_grad_(False)
            self.vae.eval()

    def train(self, mode: bool = True) -> CLAD:
        super().train(mode)
        if self.vae is not None and not next(self.vae.parameters()).requires_grad:
            self.vae.eval()  # a frozen VAE stays in eval mode
        return self

    def constraint_code(
        self,
        obs: torch.Tensor,
        text: torch.Tensor,
        sample: bool,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor | None:
        """z_c [B, mid_dim] from obs [B, 2, O], text [B, 2, Dt]; None without the branch.

        ``sample``: z_s, z_g are reparameterised draws (from ``generator``), else the means.
        """
        if self.vae is None or self.constraint is None:
            return None
        with torch.no_grad():
            z = self.vae.latents(obs, text, sample=sample, generator=generator)
        return self.constraint(z)

    def _seed_codes(
        self, obs: torch.Tensor, text: torch.Tensor, draw: bool, generator: Generators
    ) -> torch.Tensor | None:
        """z_c of every seed's rows: drawn per seed (before its x, as an unbatched call draws)
        when ``draw``, else the means' z_c once."""
        if not isinstance(generator, SeedBatch):
            return self.constraint_code(obs, text, sample=draw, generator=generator)
        if not draw:
            z_c = self.constraint_code(obs, text, sample=False)
            return None if z_c is None else generator.repeat(z_c)
        codes = [self.constraint_code(obs, text, True, g) for g in generator.generators]
        return torch.cat([c for c in codes if c is not None])

    def forward(
        self, obs: torch.Tensor, text: torch.Tensor, task: torch.Tensor, actions: torch.Tensor
    ) -> LossOutput:
        """The training loss. obs [B, 2, O], text [B, 2, Dt], task [B], actions [B, T]."""
        x0 = self.layout.pack(obs, task, actions)
        condition = self.layout.condition(obs, task, actions.shape[1])
        t = torch.randint(0, self.schedule.n_steps, (x0.shape[0],), device=x0.device)
        x_t = noised(self.schedule, x0, t, condition, self.layout)
        z_c = self.constraint_code(obs, text, sample=True)
        pred = self.unet(x_t, t, z_c, channels=self.layout.action)  # project() keeps these only
        weights = self.loss_weights
        if actions.shape[1] != weights.shape[0]:  # a horizon other than the model's
            weights = self.layout.action_weights(
                actions.shape[1], self.cfg.diffusion.end_action_weight
            )
            weights = weights.to(pred.device)
        return weighted_loss(pred, x0, weights, self.layout)

    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor,
        text: torch.Tensor,
        task_index: torch.Tensor,
        sampler: Sampler = "ddim",
        steps: int = 10,
        generator: Generators = None,
        horizon: int | None = None,
    ) -> PlanSample:
        """Plans for obs [B, 2, O], text [B, 2, Dt], task_index [B] (ĉ at test time).

        ``sampler`` is "ddim" (``steps`` deterministic steps) or "ddpm" (all N ancestral
        steps); ``generator`` seeds the initial noise (and DDPM's). The horizon defaults to the
        one the model was built for. With a ``SeedBatch`` of S generators the plans are
        [S·B] (seed-major); what draws no noise (the condition, z_c from the means) is computed
        once.
        """
        horizon = horizon or self.dims.horizon
        condition = expand(generator, self.layout.condition(obs, task_index, horizon))
        # the paper's Eq. 6 draws z_s, z_g; the default takes the posterior mean
        draw = self.vae is not None and self.cfg.vae.test_latent == "sample"
        z_c = self._seed_codes(obs, text, draw, generator)
        shape = (condition.shape[0], horizon, self.layout.width)
        x = randn(shape, generator, obs.device, obs.dtype)
        timesteps = self.schedule.timesteps(sampler, steps, self.cfg.diffusion.ddim_spacing)
        x = denoise(
            x,
            self.schedule,
            timesteps,
            lambda x_t, t: self.unet(x_t, t, z_c),
            partial(self.layout.project, condition=condition),
            sampler,
            generator,
        )
        scores = self.layout.action_scores(x).float()
        return PlanSample(actions=scores.argmax(dim=-1), action_scores=scores)
