"""The toy planner: one linear map from (o_s, o_g) to the action logits of every step, trained in
one stage of its own ("toy") on its own loss (cross-entropy), with an EMA; no diffusion, no task."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from clad.config import DataDims, RunConfig, SamplerSpec
from clad.data.windows import Batch
from clad.planners.base import Conditions, Planner, PlanSample, Stage, StageLoss
from toy_planner.options import Train


def plan_loss(net: Callable[..., Any], batch: Batch) -> StageLoss:
    logits = net(batch.obs)  # [B, T, A]
    loss = F.cross_entropy(logits.flatten(0, 1), batch.actions.flatten())
    return StageLoss(loss, {"hits": (logits.argmax(-1) == batch.actions).float().mean()})


class ToyHead(torch.nn.Module):
    def __init__(self, obs_dim: int, horizon: int, n_actions: int, bias: bool):
        super().__init__()
        self.shape = (horizon, n_actions)
        self.linear = torch.nn.Linear(2 * obs_dim, horizon * n_actions, bias=bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [B, 2, O] -> action logits [B, T, A]."""
        return self.linear(obs.flatten(1)).view(-1, *self.shape)


class ToyPlanner(Planner):
    gt_ends = True  # a baseline: the evaluation must hand it the GT ends

    def __init__(self, config: RunConfig, dims: DataDims):
        super().__init__(config, dims)
        self.head = ToyHead(dims.obs_dim, dims.horizon, dims.n_actions, config.model.bias)

    @property
    def label(self) -> str:
        return "toy"

    def stages(self, train: Train) -> list[Stage]:
        return [Stage("toy", "head", plan_loss, train.toy, ema=True, validates=True)]

    @torch.no_grad()
    def sample(
        self, inputs: Conditions, sampler: SamplerSpec, generator: torch.Generator | None
    ) -> PlanSample:
        scores = self.head(inputs.obs).float()
        return PlanSample(scores.argmax(-1), scores)

    def sampler_label(self, sampler: SamplerSpec) -> str:
        return "argmax"
