"""CLAD: the VAE, then the task classifier, then the diffusion model on the frozen VAE.

The diffusion model (``clad.planners.clad.model.CLAD``: ``unet.py``, ``schedule.py``, ``plan_layout.py``) is
conditioned on the classifier's ĉ and on the VAE's latent constraint of (o_s ⊕ N_s, o_g ⊕ N_g).
The planner never sees the ground-truth first and last actions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F

from clad.config import DataDims, RunConfig, SamplerSpec
from clad.data.windows import Batch
from clad.diffusion.classifier import TaskClassifier
from clad.diffusion.seeds import Generators, expand
from clad.planners.base import (
    Conditions,
    Planner,
    PlanSample,
    Stage,
    StageLoss,
    format_count,
    parameter_count,
)
from clad.planners.clad.model import CLAD
from clad.planners.clad.options import Train as TrainConfig

if TYPE_CHECKING:
    from clad.data.meta import RunMeta

ABLATIONS = {
    "both": "CLAD",
    "visual": "CLAD (visual-only VAE)",
    "language": "CLAD (language-only VAE)",
}


def vae_loss(vae: Callable[..., Any], batch: Batch) -> StageLoss:
    out = vae(batch.obs, batch.text)
    return StageLoss(out.loss, {"reconstruction": out.reconstruction, "kl": out.kl})


def classifier_loss(classifier: Callable[..., Any], batch: Batch) -> StageLoss:
    logits = classifier(batch.obs)
    accuracy = (logits.argmax(-1) == batch.task).float().mean()
    return StageLoss(F.cross_entropy(logits.float(), batch.task), {"accuracy": accuracy})


def diffusion_loss(model: Callable[..., Any], batch: Batch) -> StageLoss:
    out = model(batch.obs, batch.text, batch.task, batch.actions)
    return StageLoss(out.loss, {"action_error": out.action_error})


class CladPlanner(Planner):
    """The diffusion model and the task classifier (built in that order: the RNG of the init)."""

    constraint = True  # the latent constraint branch (the VAE and f)

    def __init__(self, config: RunConfig, dims: DataDims):
        super().__init__(config, dims)
        self.model = CLAD(config.model, dims, constraint=self.constraint)
        self.classifier = TaskClassifier(config.model.classifier, dims.obs_dim, dims.n_tasks)

    @property
    def label(self) -> str:
        return ABLATIONS[self.config.model.vae.inputs]

    def stages(self, train: TrainConfig) -> list[Stage]:
        vae = [Stage("vae", "model.vae", vae_loss, train.vae)] if self.model.vae else []
        return [
            *vae,
            Stage("classifier", "classifier", classifier_loss, train.classifier),
            Stage(
                "diffusion",
                "model",
                diffusion_loss,
                train.diffusion,
                ema=True,
                validates=True,
                before=self.model.freeze_vae,
            ),
        ]

    def start_from_store(self, meta: RunMeta) -> None:
        if self.model.vae is not None:
            self.model.vae.set_normalization(meta.normalization())

    batches_seeds = True

    @torch.no_grad()
    def sample(self, inputs: Conditions, sampler: SamplerSpec, generator: Generators) -> PlanSample:
        """ĉ from the classifier (once for every seed of a ``SeedBatch``), then the diffusion
        model's plan for it."""
        task = self.classifier.predict(inputs.obs)
        plan = self.model.sample(
            inputs.obs, inputs.text, task, sampler.kind, sampler.steps, generator
        )
        return replace(plan, task=expand(generator, task))

    def sampler_label(self, sampler: SamplerSpec) -> str:
        return sampler.label(self.config.model.diffusion.n_steps)

    def parameter_summary(self) -> str:
        model = self.model
        vae = format_count(parameter_count(model.vae)) if model.vae is not None else "none"
        diffusion = parameter_count(model.unet) + parameter_count(model.constraint)
        unet = format_count(parameter_count(model.unet))
        return (
            f"parameters: VAE {vae}, classifier {format_count(parameter_count(self.classifier))}, "
            f"diffusion model {format_count(diffusion)} (U-Net {unet})"
        )
