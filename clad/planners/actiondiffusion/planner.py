"""ActionDiffusion (Shi, Bürkner, Bulling) as its code has it, a baseline.

PDPP's engine (``clad.diffusion``: x0 prediction, the condition projected before and after every
network call, the end rows' actions weighted) with its two changes: the attention U-Net
(``.net``, sized by ``model.attention_unet``) and the action-embedding training noise
(``.noise``, set by ``model.actiondiffusion``). Its stages are the task classifier, then the
diffusion model with an EMA and validation; sampling starts from pure Gaussian noise and its DDIM
visits the uniform timesteps. The details and their sources: docs/planners/actiondiffusion.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from clad.config import ConfigError, DataDims, RunConfig, SamplerSpec
from clad.data.windows import Batch
from clad.diffusion.classifier import TaskClassifier
from clad.diffusion.engine import LossOutput, denoise, noised, weighted_loss
from clad.diffusion.layout import PlanLayout
from clad.diffusion.schedule import NoiseSchedule
from clad.diffusion.seeds import Generators, expand, randn
from clad.planners.actiondiffusion.net import AttentionUNet
from clad.planners.actiondiffusion.noise import ActionNoise
from clad.planners.actiondiffusion.options import Model as ModelConfig
from clad.planners.actiondiffusion.options import Train as TrainConfig
from clad.planners.base import (
    Conditions,
    Planner,
    PlanSample,
    Stage,
    StageLoss,
    format_count,
    parameter_count,
)
from clad.planners.clad.planner import classifier_loss

if TYPE_CHECKING:
    from clad.data.meta import RunMeta

NO_TEXT = (
    "method actiondiffusion: its training noise is made of the actions' text embeddings, and "
    "these windows have none (run clad-data text, then clad-data windows)"
)


class ActionDiffusionModel(nn.Module):
    """The attention U-Net, the noise schedule and the embedding noise: its loss and sampler."""

    loss_weights: torch.Tensor  # [T, W] a buffer: the weights of the model's horizon

    def __init__(self, cfg: ModelConfig, dims: DataDims, seed: int):
        super().__init__()
        self.cfg, self.horizon = cfg, dims.horizon
        self.layout = PlanLayout(dims.n_tasks, dims.n_actions, dims.obs_dim)
        self.unet = AttentionUNet(self.layout.width, cfg.attention_unet)
        self.schedule = NoiseSchedule(cfg.diffusion.n_steps, cfg.diffusion.cosine_s)
        table = torch.zeros(dims.n_actions, dims.text_dim)  # the store's: set_embeddings
        noise = cfg.actiondiffusion
        self.noise = ActionNoise(self.layout, table, noise.noise, noise.placement, seed)
        weights = self.layout.action_weights(dims.horizon, cfg.diffusion.end_action_weight)
        self.register_buffer("loss_weights", weights, persistent=False)

    def forward(self, obs: torch.Tensor, task: torch.Tensor, actions: torch.Tensor) -> LossOutput:
        """The training loss. obs [B, 2, O], task [B] (the ground truth's), actions [B, T]."""
        x0 = self.layout.pack(obs, task, actions)
        condition = self.layout.condition(obs, task, actions.shape[1])
        t = torch.randint(0, self.schedule.n_steps, (x0.shape[0],), device=x0.device)
        noise = self.noise(actions, torch.randn_like(x0))
        x_t = noised(self.schedule, x0, t, condition, self.layout, noise)
        pred = self.unet(x_t, t, channels=self.layout.action)  # project() keeps these only
        return weighted_loss(pred, x0, self.loss_weights, self.layout)

    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor,
        task: torch.Tensor,
        sampler: SamplerSpec,
        generator: Generators = None,
    ) -> PlanSample:
        """Plans for obs [B, 2, O], task [B] (ĉ), from pure noise drawn from ``generator`` (a
        ``SeedBatch``: [S·B] plans, the condition built once)."""
        condition = expand(generator, self.layout.condition(obs, task, self.horizon))
        shape = (condition.shape[0], self.horizon, self.layout.width)
        x = randn(shape, generator, obs.device, obs.dtype)
        spacing = self.cfg.diffusion.ddim_spacing
        timesteps = self.schedule.timesteps(sampler.kind, sampler.steps, spacing)
        project = partial(self.layout.project, condition=condition)
        x = denoise(x, self.schedule, timesteps, self.unet, project, sampler.kind, generator)
        scores = self.layout.action_scores(x).float()
        return PlanSample(actions=scores.argmax(dim=-1), action_scores=scores)


def diffusion_loss(model: Callable[..., Any], batch: Batch) -> StageLoss:
    out = model(batch.obs, batch.task, batch.actions)
    return StageLoss(out.loss, {"action_error": out.action_error})


class ActionDiffusionPlanner(Planner):
    """The task classifier, then the diffusion model (``--method actiondiffusion``)."""

    gt_ends = True

    def __init__(self, config: RunConfig, dims: DataDims):
        super().__init__(config, dims)
        if dims.text_dim == 0:
            raise ConfigError(NO_TEXT)
        try:
            self.model = ActionDiffusionModel(config.model, dims, config.train.seed)
        except ValueError as exc:  # a placement the sizes do not allow
            raise ConfigError(f"model.actiondiffusion.placement: {exc}") from exc
        self.classifier = TaskClassifier(config.model.classifier, dims.obs_dim, dims.n_tasks)

    @property
    def label(self) -> str:
        return "ActionDiffusion"

    def stages(self, train: TrainConfig) -> list[Stage]:
        return [
            Stage("classifier", "classifier", classifier_loss, train.classifier),
            Stage("diffusion", "model", diffusion_loss, train.diffusion, ema=True, validates=True),
        ]

    def start_from_store(self, meta: RunMeta) -> None:
        """The store's action text table becomes the noise's (a buffer: checkpoints keep it)."""
        if meta.action_text is None:
            raise ConfigError(NO_TEXT)
        self.model.noise.set_embeddings(meta.action_text)

    batches_seeds = True

    @torch.no_grad()
    def sample(self, inputs: Conditions, sampler: SamplerSpec, generator: Generators) -> PlanSample:
        """ĉ from the classifier (once for every seed), then the diffusion model's plan for it."""
        task = self.classifier.predict(inputs.obs)
        plan = self.model.sample(inputs.obs, task, sampler, generator)
        return replace(plan, task=expand(generator, task))

    def sampler_label(self, sampler: SamplerSpec) -> str:
        return sampler.label(self.config.model.diffusion.n_steps)

    def parameter_summary(self) -> str:
        classifier = format_count(parameter_count(self.classifier))
        unet = format_count(parameter_count(self.model.unet))
        return f"parameters: classifier {classifier}, diffusion model (attention U-Net) {unet}"
