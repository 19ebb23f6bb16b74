"""The run config: the data it reads, the training loop's settings, and the planner's own
options (its ``model`` and ``train`` sections, typed by the planner: ``clad.planners``).

Sizes that depend on the data (C, A, O, Dt) are not here: they come from the store
(:class:`DataDims`). The config travels into every artifact (``config.json``, checkpoints).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from clad.config.fields import at_least, require

# checkpoint selection: a carved validation split; the peers' (best test SR every eval_every
# steps, which reads the test split while training); or the last weights
Select = Literal["val", "test-peer", "last"]
SELECTS: tuple[str, ...] = typing.get_args(Select)
Device = Literal["auto", "cpu", "cuda"]
DEVICES: tuple[str, ...] = typing.get_args(Device)
# an equal SR: replaces the kept weights unless its mAcc is lower (PDPP's save_max and its
# descendants'), or never (SCHEMA's "SR > max_SR")
SelectTies = Literal["macc", "none"]
# where a run's metrics go (clad.training.loggers): metrics.jsonl, metrics.csv, or a tracker of
# the track extra (tensorboard, wandb, mlflow: offline or local unless the environment says)
Logger = Literal["jsonl", "csv", "tensorboard", "wandb", "mlflow"]
LOGGERS: tuple[str, ...] = typing.get_args(Logger)


@dataclass(frozen=True)
class TrainConfig:
    """The training loop's settings, shared by every planner; a planner's stages (their steps,
    learning rates and schedules) are fields of its subclass (``clad/planners/<name>/options.py``)."""

    batch_size: int = 256  # global batch, split over DDP ranks
    grad_clip: float = 1.0
    ema_decay: float = 0.995
    ema_every: int = 10
    ema_start: int = 400  # before this step the EMA copies the weights
    checkpoint_every: int = 1000
    eval_every: int = 2000  # validation SR of the EMA weights; picks best.pt
    eval_every_epochs: int = 0  # > 0: validate every N epochs of the train windows instead
    val_windows: int = 512  # validation subset sampled for model selection (0: all)
    log_every: int = 50
    seed: int = 0
    device: Device = "auto"
    amp: bool = True  # bfloat16 autocast on CUDA (ignored on CPU)
    select: Select = "val"  # which weights best.pt keeps (SELECTS); recorded in run.json
    select_ties: SelectTies = "macc"  # what an equal SR does to the kept weights
    compile: bool = False  # torch.compile the networks
    # 0: each epoch a uniform permutation of the windows; N > 0: chunks in a shuffled order and
    # windows shuffled within N of their read position (clad.data.shuffle), so a store too large
    # for memory streams whole chunks in order instead of reading every chunk every batch
    shuffle_buffer: int = 0
    # torch threads; 0: as the process has them (clad-train: the cores available to it,
    # clad.training.threads); never changes what is computed, so a resume may change it
    threads: int = 0
    loggers: tuple[Logger, ...] = ("jsonl",)  # LOGGERS; changes nothing a run computes
    # AdamW's kernels: "fused" (one kernel a step: 6-10 % faster a step on a CPU, fewer launches
    # on a GPU) or "foreach" (torch's multi-tensor ones, bitwise equal to its per-parameter loop,
    # which every run saved without this field used: a saved config reads as "foreach" then)
    optimizer: Literal["foreach", "fused"] = "fused"
    # steps between checks that the loss is finite, each a host sync on a GPU (a sync every
    # step keeps the host from queueing the next step); also checked on every logging,
    # validation and checkpoint step and at a stage's end, so no checkpoint holds a NaN's weights
    check_every: int = 10

    def __post_init__(self) -> None:
        names = self.loggers
        require(len(set(names)) == len(names), "loggers", f"names one twice: {list(names)}")
        at_least(
            self,
            1,
            "batch_size",
            "ema_every",
            "checkpoint_every",
            "eval_every",
            "log_every",
            "check_every",
        )
        at_least(
            self,
            0,
            "grad_clip",
            "ema_start",
            "val_windows",
            "eval_every_epochs",
            "shuffle_buffer",
            "threads",
        )
        require(0 <= self.ema_decay <= 1, "ema_decay", f"must be in [0, 1], got {self.ema_decay!r}")


@dataclass(frozen=True)
class DataConfig:
    store: str = "features.zarr"
    dataset: str = ""
    setting: Literal["pdpp", "kepp", "fmb", "schema"] = "kepp"  # schemas.layout.SETTINGS
    horizon: int = 3
    # "carve": validation = a seeded fraction of the train videos (the store's own "val" videos,
    # such as the annotated videos in no PDPP list, are then used by nothing);
    # "store": the store's "val" split (carving only when it is empty)
    val_source: Literal["carve", "store"] = "carve"
    val_fraction: float = 0.1  # of the train videos, when carving
    val_seed: int = 0
    memory_limit_bytes: int = 0  # 0: the reader's default
    # train on windows whose upstream stages changed since they were built (validate: stale)
    allow_stale: bool = False

    def __post_init__(self) -> None:
        require(0.0 < self.val_fraction < 1.0, "val_fraction", "must be in (0, 1)")
        at_least(self, 1, "horizon")
        at_least(self, 0, "memory_limit_bytes")
        require(self.val_source in ("carve", "store"), "val_source", "carve or store")


@dataclass(frozen=True)
class RunConfig:
    method: str = "clad"  # the planner (clad.planners); recorded in every checkpoint
    preset: str = "paper"  # the sizes (clad.config.presets)
    data: DataConfig = field(default_factory=DataConfig)
    model: Any = None  # the planner's model options (its options module's Model)
    train: Any = None  # its TrainConfig subclass: the loop's settings and its stages
    out_dir: str = ""  # the run directory; "" lets clad-train name it
    recipe: str = ""  # the recipe applied over the preset (clad.recipes); "" for none
    protocol: str = ""  # the protocol applied over the options (clad.protocols); "" for none


@dataclass(frozen=True)
class SamplerSpec:
    """How a model samples: DDIM with ``steps`` steps, or DDPM over all N steps."""

    kind: Literal["ddim", "ddpm"] = "ddim"
    steps: int = 10  # DDIM steps; ignored by DDPM, which always takes all N

    @classmethod
    def parse(cls, text: str) -> SamplerSpec:
        """``"ddim:10"``, ``"ddim"`` (10 steps) or ``"ddpm"``."""
        kind, _, steps = text.strip().partition(":")
        if kind not in ("ddim", "ddpm") or (steps and not steps.isdigit()):
            raise ValueError(f"sampler {text!r}: expected ddim:STEPS or ddpm")
        if kind == "ddpm" and steps:
            raise ValueError(f"sampler {text!r}: ddpm always takes all N steps; write ddpm")
        spec = cls(kind, int(steps) if steps else 10)  # type: ignore[arg-type]
        if spec.steps < 1:
            raise ValueError(f"sampler {text!r}: needs at least one step")
        return spec

    def label(self, n_steps: int) -> str:
        """``ddim:10`` or ``ddpm:200`` (the model's N); DDIM never takes more than N steps."""
        return f"ddpm:{n_steps}" if self.kind == "ddpm" else f"ddim:{min(self.steps, n_steps)}"


@dataclass(frozen=True)
class DataDims:
    """The sizes a model takes from the store."""

    n_tasks: int  # C
    n_actions: int  # A
    obs_dim: int  # O = M * D
    text_dim: int  # Dt
    horizon: int  # T
    m_frames: int = 3  # M frames per observation
    states_dim: int = 0  # Dd of the state descriptions a planner reads (SCHEMA), 0: none
