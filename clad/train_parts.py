"""Parts of the training loop, each testable alone: EMA, LR schedule, metrics log."""

from __future__ import annotations

import contextlib
import copy
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from clad import ddp
from clad.config import RunConfig, StageConfig

STAGES = ("vae", "classifier", "diffusion")


class EMA:
    """Exponential moving average of a model's weights (diffuser's schedule).

    Every ``every`` steps: before ``start`` the average is reset to the weights, after it
    moves toward them by ``1 - decay``.
    """

    def __init__(self, model: nn.Module, decay: float, every: int, start: int):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.decay, self.every, self.start = decay, every, start

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        if step % self.every:
            return
        if step < self.start:
            self.model.load_state_dict(model.state_dict())
            return
        for avg, new in zip(self.model.parameters(), model.parameters(), strict=True):
            avg.lerp_(new, 1.0 - self.decay)
        for avg, new in zip(self.model.buffers(), model.buffers(), strict=True):
            avg.copy_(new)


def lr_factor(stage: StageConfig) -> Callable[[int], float]:
    """Linear warm-up from 1 % to the full rate, then ×decay_gamma every decay_every steps."""

    def factor(step: int) -> float:
        if step < stage.warmup_steps:
            return 0.01 + 0.99 * step / stage.warmup_steps
        if stage.decay_every <= 0:
            return 1.0
        return stage.decay_gamma ** ((step - stage.warmup_steps) // stage.decay_every)

    return factor


class MetricsLog:
    """Appends one JSON object per record to ``metrics.jsonl`` (and TensorBoard when installed)."""

    def __init__(self, run_dir: Path, enabled: bool):
        self.path = run_dir / "metrics.jsonl"
        self.enabled = enabled
        self.board = _tensorboard(run_dir) if enabled else None

    def write(self, stage: str, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        record = {"stage": stage, "step": step, "time": round(time.time(), 3), **values}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.board is not None:
            for key, value in values.items():
                self.board.add_scalar(f"{stage}/{key}", value, step)


def _tensorboard(run_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


def autocast(config: RunConfig, ctx: ddp.DistContext) -> contextlib.AbstractContextManager:
    if ctx.device.type == "cuda" and config.train.amp:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()
