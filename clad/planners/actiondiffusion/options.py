"""ActionDiffusion's options: its attention U-Net and training noise over the shared diffusion
sections, and its two training stages (task classifier, diffusion)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from clad.config.fields import at_least, require
from clad.config.run import TrainConfig
from clad.config.sections import (
    ClassifierConfig,
    DiffusionConfig,
    StageConfig,
    classifier_stage,
    diffusion_stage,
)

NoiseMode = Literal["multi_add", "single_add"]  # clad.planners.actiondiffusion.noise
NoisePlacement = Literal["subsample", "slice"]


@dataclass(frozen=True)
class AttentionUNetConfig:
    """ActionDiffusion's attention U-Net (``clad.planners.actiondiffusion.net``). Its code's widths per dataset:
    512 x (1, 2, 4) for CrossTask and COIN, 256 x (1, 2, 4, 8) for NIV."""

    dim: int = 512  # width of the first level
    dim_mults: tuple[int, ...] = (1, 2, 4)  # width multiplier per level; the length never changes
    heads: int = 4  # attention heads at every level
    mid_heads: int = 16  # attention heads of the mid block
    dropout: float = 0.5  # on the residual blocks' skip input
    n_groups: int = 32  # GroupNorm groups

    def __post_init__(self) -> None:
        at_least(self, 1, "dim", "heads", "mid_heads", "n_groups")
        require(len(self.dim_mults) > 0, "dim_mults", "needs at least one level")
        require(all(m >= 1 for m in self.dim_mults), "dim_mults", "must all be >= 1")
        for width in (self.dim * m for m in self.dim_mults):
            require(width % self.n_groups == 0, "n_groups", f"must divide width {width}")
            require(width % self.heads == 0, "heads", f"must divide width {width}")
        mid = self.dim * self.dim_mults[-1]
        require(mid % self.mid_heads == 0, "mid_heads", f"must divide the mid width {mid}")
        require(0 <= self.dropout < 1, "dropout", f"must be in [0, 1), got {self.dropout!r}")


@dataclass(frozen=True)
class ActionDiffusionConfig:
    """ActionDiffusion's training noise (``clad.planners.actiondiffusion.noise``); its DDIM spacing is
    ``diffusion.ddim_spacing`` ("uniform" in its code)."""

    # multi_add: row j's noise holds the running sum of the GT actions' text embeddings up to j;
    # single_add: row j's embedding alone
    noise: NoiseMode = "multi_add"
    # subsample: A random dims of each embedding fill the action block (its CrossTask and NIV;
    # single_add: a Dt-wide slice anywhere in the row); slice: a Dt-wide slice of the action
    # block at a random offset (its COIN: needs A > Dt)
    placement: NoisePlacement = "subsample"


@dataclass(frozen=True)
class Model:
    attention_unet: AttentionUNetConfig = field(default_factory=AttentionUNetConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    actiondiffusion: ActionDiffusionConfig = field(default_factory=ActionDiffusionConfig)


@dataclass(frozen=True)
class Train(TrainConfig):
    extendable: ClassVar[tuple[str, ...]] = ("classifier", "diffusion")  # more steps resume a run
    classifier: StageConfig = field(default_factory=classifier_stage)
    diffusion: StageConfig = field(default_factory=diffusion_stage)
