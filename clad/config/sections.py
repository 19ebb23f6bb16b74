"""The config sections several planners share: the temporal U-Net, the task classifier, the
diffusion, and a training stage's optimisation (in steps, or in epochs). Each planner's own
sections live in its folder (``clad/planners/<name>/options.py``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from clad.config.fields import at_least, require

Sampler = Literal["ddpm", "ddim"]
# DDIM timesteps: "trailing" from N-1 (199, 179, ..., 19); "uniform", the peers' (180, ..., 20, 0)
DdimSpacing = Literal["trailing", "uniform"]


@dataclass(frozen=True)
class UNetConfig:
    dim: int = 512  # width of the first level
    dim_mults: tuple[int, ...] = (1, 2, 4)  # width multiplier per level; mid = dim * last
    kernel_size: int = 3  # temporal conv of the residual blocks
    updown_kernel: int = 1  # 1: length stays T (paper); 2: PDPP's T -> T-1 per level
    n_groups: int = 32  # GroupNorm groups
    zero_final: bool = False  # zero-initialise the final conv block's conv (the peers' code does)

    def __post_init__(self) -> None:
        at_least(self, 1, "dim", "kernel_size", "n_groups")
        require(len(self.dim_mults) > 0, "dim_mults", "needs at least one level")
        require(all(m >= 1 for m in self.dim_mults), "dim_mults", "must all be >= 1")
        require(self.updown_kernel in (1, 2), "updown_kernel", "must be 1 or 2")
        for width in (self.dim * m for m in self.dim_mults):
            require(width % self.n_groups == 0, "n_groups", f"must divide width {width}")

    @property
    def mid_dim(self) -> int:
        return self.dim * self.dim_mults[-1]


@dataclass(frozen=True)
class ClassifierConfig:
    hidden: int = 0  # first layer width; 0: O // 3 (PDPP's head)
    wide: int = 0  # middle layer width; 0: 4 * O

    def __post_init__(self) -> None:
        at_least(self, 0, "hidden", "wide")


@dataclass(frozen=True)
class DiffusionConfig:
    n_steps: int = 200  # N (use 50 for NIV)
    cosine_s: float = 0.008
    end_action_weight: float = 10.0  # loss weight of the first and last rows' action entries
    sampler: Sampler = "ddim"  # used for validation
    sample_steps: int = 10  # DDIM steps (DDPM always takes all N)
    ddim_spacing: DdimSpacing = "trailing"  # which timesteps DDIM visits

    def __post_init__(self) -> None:
        at_least(self, 1, "n_steps", "sample_steps")
        at_least(self, 0, "end_action_weight", "cosine_s")
        n, k = self.n_steps, self.sample_steps
        require(k <= n, "sample_steps", f"must be <= n_steps ({n}), got {k}")


@dataclass(frozen=True)
class StageConfig:
    """Optimisation of one training stage (VAE, classifier, diffusion)."""

    steps: int = 1000
    lr: float = 5e-4
    weight_decay: float = 0.0
    warmup_steps: int = 100  # linear warm-up from warmup_start * lr
    warmup_start: float = 0.01  # lr factor at step 0 (the peers' warm-up starts from 0)
    decay_every: int = 0  # multiply lr by decay_gamma every this many steps; 0: never
    decay_gamma: float = 0.5

    def __post_init__(self) -> None:
        at_least(self, 1, "steps")
        at_least(self, 0, "weight_decay", "warmup_steps", "decay_every")
        require(self.lr > 0, "lr", f"must be > 0, got {self.lr!r}")
        require(
            0 < self.decay_gamma <= 1, "decay_gamma", f"must be in (0, 1], got {self.decay_gamma!r}"
        )
        require(
            0 <= self.warmup_start <= 1,
            "warmup_start",
            f"must be in [0, 1], got {self.warmup_start!r}",
        )


@dataclass(frozen=True)
class EpochStageConfig:
    """A stage counted in epochs of the run's train windows, with a step decay per epochs
    (SCHEMA's AdamW + StepLR, its CrossTask script; COIN 5e-3, NIV 3e-3). Steps per epoch are
    ceil(train windows / batch_size), as its loader without drop_last has them."""

    epochs: int = 500
    lr: float = 4e-3
    weight_decay: float = 0.01  # AdamW's default: its --weight_decay never reaches the optimiser
    decay_epochs: int = 40  # its StepLR step_size
    decay_gamma: float = 0.65

    def __post_init__(self) -> None:
        at_least(self, 1, "epochs", "decay_epochs")
        at_least(self, 0, "weight_decay")
        require(self.lr > 0, "lr", f"must be > 0, got {self.lr!r}")
        require(
            0 < self.decay_gamma <= 1, "decay_gamma", f"must be in (0, 1], got {self.decay_gamma!r}"
        )

    def stage(self, steps_per_epoch: int) -> StageConfig:
        """The same schedule in optimiser steps: no warm-up, x gamma every decay_epochs."""
        return StageConfig(
            steps=self.epochs * steps_per_epoch,
            lr=self.lr,
            weight_decay=self.weight_decay,
            warmup_steps=0,
            decay_every=self.decay_epochs * steps_per_epoch,
            decay_gamma=self.decay_gamma,
        )


def classifier_stage() -> StageConfig:
    """The task classifier's stage at the paper's defaults (CLAD, PDPP, ActionDiffusion)."""
    return StageConfig(steps=3000, lr=1e-4)


def diffusion_stage() -> StageConfig:
    """A diffusion model's stage at the paper's defaults (CLAD, PDPP, ActionDiffusion, both of
    KEPP's models)."""
    return StageConfig(steps=24000, warmup_steps=2000, decay_every=8000)
