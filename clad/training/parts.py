"""The training loop's helpers, each testable alone: EMA, LR schedule, autocast (the metrics
log: ``clad.training.loggers``).

They live beside ``clad.training.loop`` rather than in it to keep the loop's file under ~350 lines.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable

import torch
from torch import nn

from clad.config import RunConfig, StageConfig
from clad.planners.base import Planner
from clad.training import ddp


class EMA:
    """Exponential moving average of a planner's weights (diffuser's schedule).

    A copy of the whole planner, so it samples and validates as the planner does; a stage
    averages only its own module into it. Every ``every`` steps: before ``start`` the average
    is reset to the weights, after it moves toward them by ``1 - decay``.
    """

    def __init__(self, planner: Planner, decay: float, every: int, start: int):
        self.model: Planner = copy.deepcopy(planner)
        self.model.eval().requires_grad_(False)
        self.decay, self.every, self.start = decay, every, start

    @torch.no_grad()
    def update(self, planner: nn.Module, module: str, step: int) -> None:
        """Average ``planner``'s submodule ``module`` ("" for all of it) after ``step`` steps."""
        if step % self.every:
            return
        model, average = planner.get_submodule(module), self.model.get_submodule(module)
        if step < self.start:
            average.load_state_dict(model.state_dict())
            return
        for avg, new in zip(average.parameters(), model.parameters(), strict=True):
            avg.lerp_(new, 1.0 - self.decay)
        for buffer, value in zip(average.buffers(), model.buffers(), strict=True):
            buffer.copy_(value)


def lr_factor(stage: StageConfig) -> Callable[[int], float]:
    """Linear warm-up from ``warmup_start`` (1 %; the peers': 0) to the full rate, then
    ×decay_gamma every decay_every steps counted from the warm-up's end (PDPP's lambda)."""
    start = stage.warmup_start

    def factor(step: int) -> float:
        if step < stage.warmup_steps:
            return start + (1.0 - start) * step / stage.warmup_steps
        if stage.decay_every <= 0:
            return 1.0
        return stage.decay_gamma ** ((step - stage.warmup_steps) // stage.decay_every)

    return factor


def autocast(config: RunConfig, ctx: ddp.DistContext) -> contextlib.AbstractContextManager:
    if ctx.device.type == "cuda" and config.train.amp:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()
