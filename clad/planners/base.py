"""What every planner is: its stages, its loss per stage, how it samples a plan, what it needs.

A planner is an ``nn.Module`` holding all its networks, so one state dict is its checkpoint. The
training loop (``clad.training.loop``) runs the stages it declares, in order, each on its own loss;
``clad-eval`` and ``clad-plan`` call :meth:`Planner.sample` and read :attr:`Planner.gt_ends`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import torch
from torch import nn

from clad.config import DataDims, RunConfig, SamplerSpec, StageConfig
from clad.diffusion.seeds import ALIGN, Generators, SeedBatch

if TYPE_CHECKING:
    from clad.data.meta import RunMeta
    from clad.data.splits import TrainSplits
    from clad.data.windows import Batch, WindowStore


class Conditions(Protocol):
    """What a plan is conditioned on: a ``clad.data.windows.Batch``, or :class:`PlanInputs`."""

    @property
    def obs(self) -> torch.Tensor: ...  # [B, 2, O] start and goal observations

    @property
    def text(self) -> torch.Tensor: ...  # [B, 2, Dt] start and goal descriptions, embedded


@dataclass(frozen=True)
class PlanInputs:
    """Conditions of new inputs (``clad-plan``), where there are no windows."""

    obs: torch.Tensor  # [B, 2, O]
    text: torch.Tensor  # [B, 2, Dt]


@dataclass
class StageLoss:
    """A stage's loss on one batch, with the detached scalars to log beside it.

    The extras become floats on logging steps only: a float() every step would wait for the GPU
    between the forward and the backward pass.
    """

    loss: torch.Tensor  # scalar
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


@dataclass
class PlanSample:
    actions: torch.Tensor  # [B, T] int64, argmax of the scores (ties -> lowest index)
    action_scores: torch.Tensor  # [B, T, A]
    task: torch.Tensor | None = None  # [B] int64: the task it planned for (ĉ), when it has one
    # other plans [B, T] of the same call, by label; clad-eval reports each as a row of its own,
    # "<method> (<label>)" with <label> as its sampler (SCHEMA: "argmax", without Viterbi)
    variants: dict[str, torch.Tensor] = field(default_factory=dict)


# the module of the stage (or its DDP / torch.compile wrapper) and a batch on its device
StageLossFn = Callable[[Callable[..., Any], "Batch"], StageLoss]


@dataclass(frozen=True)
class TrainWindows:
    """What a stage's ``prepare`` reads before its first step (KEPP: the step model's ends of
    every train window, from which its plan model's training paths are retrieved)."""

    batches: Callable[[], Iterator[Batch]]  # every train window once, in order, on the device
    averaged: Planner | None  # the planner's EMA copy (None while no stage has kept one)


@dataclass(frozen=True)
class Stage:
    """One training stage: an optimiser over one module's trainable parameters, its own loss."""

    name: str  # in progress, metrics.jsonl and the batch stream (clad.data.batches.stage_stream)
    module: str  # the submodule it trains, a path in the planner ("" for the whole planner)
    loss: StageLossFn
    optim: StageConfig  # steps, lr, warm-up and decay (a section of train)
    ema: bool = False  # keep an EMA copy of the planner in which this module is averaged
    validates: bool = False  # the SR on the validation subset every eval_every steps -> best.pt
    before: Callable[[], None] | None = None  # at the stage's start, e.g. freeze what it reads
    # after ``before`` when steps remain (again on resume: it must not draw from the global RNG)
    prepare: Callable[[TrainWindows], None] | None = None
    # under the peers' selection (train.select = "test-peer"): the plans [B, T] by which this
    # stage's own weights are scored every validation period, the best restored at its end
    # (KEPP's step model: its ends around zeroed middles, as its step/main_distributed.py scores)
    own_plans: Callable[[Planner, Batch, SamplerSpec, torch.Generator], torch.Tensor] | None = None


class Planner(nn.Module, ABC):
    """The interface of a planner; subclasses are registered in ``clad.planners.PLANNERS``."""

    gt_ends: ClassVar[bool] = False  # the paper's protocol gives it the GT first and last actions
    # ``sample`` takes a SeedBatch (its draws go through clad.diffusion.seeds): one call samples
    # every seed of clad-eval; otherwise one call per seed
    batches_seeds: ClassVar[bool] = False

    def __init__(self, config: RunConfig, dims: DataDims):
        super().__init__()
        self.config, self.dims = config, dims

    @property
    @abstractmethod
    def label(self) -> str:
        """The method's name in tables (``CLAD``, ``PDPP``, an ablation's name)."""

    @abstractmethod
    def stages(self, train: Any) -> list[Stage]:
        """The stages to train, in order, with the run's optimisation settings (its ``Train``
        options: a resumed run's own, which may extend the steps of the checkpointed config)."""

    @abstractmethod
    def sample(self, inputs: Conditions, sampler: SamplerSpec, generator: Generators) -> PlanSample:
        """Plans of the model's horizon for ``inputs``; ``generator`` seeds every draw (a
        ``SeedBatch`` of S seeds, where ``batches_seeds``: S·B plans, seed-major)."""

    def sample_seeds(
        self,
        inputs: Conditions,
        sampler: SamplerSpec,
        generators: Sequence[torch.Generator],
        max_rows: int = 0,
    ) -> list[PlanSample]:
        """One sample per generator, each what ``sample`` with that generator alone gives
        (bitwise on the CPU). Where the planner ``batches_seeds`` and the batch size is a
        multiple of ``clad.diffusion.seeds.ALIGN``, as many seeds as fit in ``max_rows`` rows
        (0: all) share one call."""
        rows = int(inputs.obs.shape[0])
        per_call = len(generators) if max_rows <= 0 else max(1, max_rows // max(rows, 1))
        if not self.batches_seeds or per_call < 2 or rows % ALIGN:
            return [self.sample(inputs, sampler, g) for g in generators]
        samples = []
        for lo in range(0, len(generators), per_call):
            seeds = SeedBatch(tuple(generators[lo : lo + per_call]))
            samples += split_sample(self.sample(inputs, sampler, seeds), len(seeds))
        return samples

    @abstractmethod
    def sampler_label(self, sampler: SamplerSpec) -> str:
        """How it sampled, for tables: ``ddim:10``, ``ddpm:200``."""

    @classmethod
    def store_dims(cls, config: RunConfig, dims: DataDims, ws: WindowStore) -> DataDims:
        """The sizes a fresh planner is built with: the windows' ``dims``, with those of what
        the method alone reads (SCHEMA: its descriptions' Dd); checkpoints keep them. A store
        the method cannot plan on is refused here, in one line."""
        return dims

    def start_from_store(self, meta: RunMeta) -> None:  # noqa: B027 - most planners need nothing
        """Take the store facts a fresh planner needs before training (not when loaded)."""

    def read_store(self, splits: TrainSplits) -> None:  # noqa: B027 - most planners need nothing
        """Copy into buffers what a fresh planner reads from the store beyond ``RunMeta``
        (SCHEMA: its descriptions, the train transitions, how many windows train), so that a
        checkpoint alone rebuilds it; never called on a loaded planner."""

    def parameter_summary(self) -> str:
        """One line of parameter counts, printed when training starts."""
        return f"planner {format_count(parameter_count(self))}"


def split_sample(sample: PlanSample, n: int) -> list[PlanSample]:
    """A sample of n·B rows (seed-major) as n samples of B rows."""
    actions, scores = sample.actions.chunk(n), sample.action_scores.chunk(n)
    tasks = sample.task.chunk(n) if sample.task is not None else (None,) * n
    variants = {label: v.chunk(n) for label, v in sample.variants.items()}
    return [
        PlanSample(actions[s], scores[s], tasks[s], {k: v[s] for k, v in variants.items()})
        for s in range(n)
    ]


def parameter_count(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def format_count(n: int) -> str:
    return f"{n / 1e6:.2f} M" if n >= 100_000 else f"{n / 1e3:.1f} k"
