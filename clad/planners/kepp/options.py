"""KEPP's options: its plan model's end weight over the shared diffusion sections (both of its
models use ``unet`` and ``diffusion``), and its two training stages (step model, plan model)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from clad.config.fields import at_least
from clad.config.run import TrainConfig
from clad.config.sections import DiffusionConfig, StageConfig, UNetConfig, diffusion_stage


@dataclass(frozen=True)
class KeppConfig:
    """KEPP's plan model (``clad.planners.kepp.planner``); its step model weighs its ends by
    ``diffusion.end_action_weight`` (10, PDPP's), both use ``unet`` and ``diffusion``."""

    plan_end_weight: float = 5.0  # plan model: loss weight of the first and last rows' actions

    def __post_init__(self) -> None:
        at_least(self, 0, "plan_end_weight")


@dataclass(frozen=True)
class Model:
    unet: UNetConfig = field(default_factory=UNetConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    kepp: KeppConfig = field(default_factory=KeppConfig)


@dataclass(frozen=True)
class Train(TrainConfig):
    # more steps resume a run: the plan model's (the step model's ends feed its training paths)
    extendable: ClassVar[tuple[str, ...]] = ("diffusion",)
    step: StageConfig = field(default_factory=diffusion_stage)  # the step model
    diffusion: StageConfig = field(default_factory=diffusion_stage)  # the plan model
