"""The toy planner's options: no model sizes of its own, one training stage ("toy")."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from clad.config import StageConfig, TrainConfig


@dataclass(frozen=True)
class Model:
    bias: bool = True  # the linear head's bias


@dataclass(frozen=True)
class Train(TrainConfig):
    extendable: ClassVar[tuple[str, ...]] = ("toy",)  # more steps resume a run
    toy: StageConfig = field(default_factory=lambda: StageConfig(steps=6, lr=1e-3, warmup_steps=2))
