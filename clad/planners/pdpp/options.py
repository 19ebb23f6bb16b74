"""PDPP's options: the shared diffusion sections without CLAD's constraint branch, and its two
training stages (task classifier, diffusion)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from clad.config.run import TrainConfig
from clad.config.sections import (
    ClassifierConfig,
    DiffusionConfig,
    StageConfig,
    UNetConfig,
    classifier_stage,
    diffusion_stage,
)


@dataclass(frozen=True)
class Model:
    unet: UNetConfig = field(default_factory=UNetConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)


@dataclass(frozen=True)
class Train(TrainConfig):
    extendable: ClassVar[tuple[str, ...]] = ("classifier", "diffusion")  # more steps resume a run
    classifier: StageConfig = field(default_factory=classifier_stage)
    diffusion: StageConfig = field(default_factory=diffusion_stage)
