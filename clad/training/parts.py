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
        """Average ``planner``'s submodule ``module`` ("" for all of it) after ``step`` steps.

        One multi-tensor kernel per list (``torch._foreach_*``) instead of one per tensor: the
        same ``lerp`` and ``copy`` per element, so bitwise the per-tensor loop (tested).
        """
        if step % self.every:
            return
        model, average = planner.get_submodule(module), self.model.get_submodule(module)
        averages: list[torch.Tensor] = list(average.parameters())
        weights: list[torch.Tensor] = list(model.parameters())
        if len(averages) != len(weights):
            raise ValueError(f"EMA of {module!r}: {len(averages)} parameters, {len(weights)}")
        copies = [*average.buffers()], [*model.buffers()]
        if step < self.start:
            copies = [*averages, *copies[0]], [*weights, *copies[1]]
        elif averages:
            torch._foreach_lerp_(averages, weights, 1.0 - self.decay)
        if copies[0]:
            torch._foreach_copy_(*copies)


class LossWatch:
    """Whether a stage's losses stay finite, kept on the device until ``check``: reading each
    loss (``float``) would make the host wait for a GPU every step. ``check`` raises the one
    ``FloatingPointError`` a non-finite loss always raised, naming its step and value."""

    def __init__(self, stage: str, device: torch.device):
        self.stage = stage
        self._first = torch.tensor([-1.0, 0.0], dtype=torch.float64, device=device)
        self._pending = False

    def add(self, loss: torch.Tensor, step: int) -> None:
        """Note ``loss`` of ``step``: the first non-finite one is kept (step and value)."""
        new = ~torch.isfinite(loss) & (self._first[0] < 0)
        seen = torch.stack([torch.full_like(self._first[0], step), loss.double()])
        self._first = torch.where(new, seen, self._first)
        self._pending = True

    def check(self) -> None:
        """Raise if a loss since the stage began was not finite (one sync)."""
        if not self._pending:
            return
        self._pending = False
        step, value = self._first.tolist()
        if step >= 0:
            raise FloatingPointError(f"{self.stage} step {int(step)}: loss is {value}")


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
