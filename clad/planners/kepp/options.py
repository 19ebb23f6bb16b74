"""KEPP's options: its plan model's end weight over the shared diffusion sections (both of its
models use ``unet`` and ``diffusion``), and its two training stages (step model, plan model)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from clad.config.fields import at_least
from clad.config.run import TrainConfig
from clad.config.sections import DiffusionConfig, StageConfig, UNetConfig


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
    extendable: ClassVar[tuple[str, ...]] = (
        "diffusion",
    )  # the plan model; the step model's ends feed its training paths  # more steps resume a run
    step: StageConfig = field(  # the step model; the plan model trains in ``diffusion``
        default_factory=lambda: StageConfig(steps=24000, warmup_steps=2000, decay_every=8000)
    )
    diffusion: StageConfig = field(
        default_factory=lambda: StageConfig(steps=24000, warmup_steps=2000, decay_every=8000)
    )
