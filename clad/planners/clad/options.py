"""CLAD's options: the constraint branch (the VAE and f) over the shared diffusion sections, and
its three training stages (VAE, task classifier, diffusion)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from clad.config.fields import at_least
from clad.config.run import TrainConfig
from clad.config.sections import (
    ClassifierConfig,
    DiffusionConfig,
    StageConfig,
    UNetConfig,
    classifier_stage,
    diffusion_stage,
)

VAEInputs = Literal["both", "visual", "language"]


@dataclass(frozen=True)
class VAEConfig:
    inputs: VAEInputs = "both"  # what x_s, x_g hold: o ⊕ N (both), o only, N only
    hidden: int = 512  # one hidden layer in the encoder and in the decoder
    latent: int = 128
    kl_weight: float = 1.0
    # z_s, z_g when sampling a plan: the posterior mean, or a draw (the paper's Eq. 6)
    test_latent: Literal["mean", "sample"] = "mean"

    def __post_init__(self) -> None:
        at_least(self, 1, "hidden", "latent")
        at_least(self, 0, "kl_weight")


@dataclass(frozen=True)
class Model:
    constraint_hidden: int = 2048  # hidden width of f: 2·latent -> hidden -> mid_dim
    unet: UNetConfig = field(default_factory=UNetConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        at_least(self, 1, "constraint_hidden")


@dataclass(frozen=True)
class Train(TrainConfig):
    extendable: ClassVar[tuple[str, ...]] = (
        "vae",
        "classifier",
        "diffusion",
    )  # more steps resume a run
    vae: StageConfig = field(default_factory=lambda: StageConfig(steps=3000, lr=1e-3))
    classifier: StageConfig = field(default_factory=classifier_stage)
    diffusion: StageConfig = field(default_factory=diffusion_stage)
