"""The CPU guard: before a full-size run trains on a CPU, time a few steps and say how long the
whole run would take, with the ``small`` preset as the alternative (the paper's 165 M parameters
train for days on a CPU; ``small`` in minutes).

The probe trains a copy of the planner (its own optimiser, the run's real batches) inside a
forked RNG, so the run itself draws and computes exactly what it would have without it.
"""

from __future__ import annotations

import copy
import time
from typing import TYPE_CHECKING, Any

import torch

from clad.config import CPU_PRESETS, RunConfig

if TYPE_CHECKING:
    from clad.planners.base import Stage

# ``run`` below is a clad.training.loop.Run (config, ctx, state, batches); typed Any because the
# loop imports this module, and an import back, even a type-time one, would be a cycle
Run = Any

PROBE_STEPS = 2  # timed steps a stage, after one untimed (the first step allocates)


def needs_guard(run: Run) -> bool:
    """A full-size preset (not ``tiny`` or ``small``) training on a CPU, in one process."""
    return (
        run.ctx.device.type == "cpu"
        and run.ctx.world_size == 1
        and run.config.preset not in CPU_PRESETS
    )


def seconds_per_step(run: Run) -> dict[str, float]:
    """Measured seconds a step of each stage with steps left (a stage that must ``prepare``
    first, KEPP's plan model, is left out: the others stand in for it)."""
    planner = copy.deepcopy(run.state.planner)
    measured: dict[str, float] = {}
    with torch.random.fork_rng(devices=[]):
        for stage in planner.stages(run.config.train):
            if stage.before is not None:
                stage.before()
            if stage.prepare is None and run.state.progress.get(stage.name, 0) < stage.optim.steps:
                measured[stage.name] = _time_stage(run, planner, stage)
    return measured


def _time_stage(run: Run, planner: torch.nn.Module, stage: Stage) -> float:
    module = planner.get_submodule(stage.module)
    module.train()
    params = [p for p in module.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=stage.optim.lr)
    times = []
    for step in range(PROBE_STEPS + 1):
        start = time.perf_counter()
        out = stage.loss(module, run.batches(stage.name, step))
        optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    return sum(times[1:]) / PROBE_STEPS


def guard_lines(run: Run) -> list[str]:
    """What is printed before a full-size run trains on a CPU: its estimated time and the
    ``small`` preset's command."""
    measured = seconds_per_step(run)
    left = {
        s.name: s.optim.steps - run.state.progress.get(s.name, 0)
        for s in run.state.planner.stages(run.config.train)
    }
    left = {name: n for name, n in left.items() if n > 0}
    if not left or not measured:
        return []
    mean = sum(measured.values()) / len(measured)
    total = sum(n * measured.get(name, mean) for name, n in left.items())
    data, method = run.config.data, run.config.method
    small = (
        f"clad-train --store {data.store} --dataset {data.dataset} --setting {data.setting} "
        f"--T {data.horizon} --preset small" + ("" if method == "clad" else f" --method {method}")
    )
    return [
        f"warning: the {run.config.preset} preset on a CPU: about {duration(total)} for "
        f"{sum(left.values()):,} steps (measured: {PROBE_STEPS} steps a stage, "
        f"{mean:.2f} s a step), validation not counted",
        f"  minutes on a CPU instead: {small}",
        "  or train on a GPU: --device cuda with a CUDA build of torch (README: TORCH_SPEC)",
    ]


def duration(seconds: float) -> str:
    for unit, size in (("days", 86400), ("hours", 3600), ("minutes", 60)):
        if seconds >= 2 * size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.0f} s"


def probe_config(config: RunConfig) -> dict[str, tuple[int, float | None]]:
    """Each stage's steps and measured seconds a step (None: not timed, a stage that must
    ``prepare`` first) for a run of ``config`` on this machine's CPU, writing nothing: the
    planner built and timed as :func:`seconds_per_step` times it (``clad-exp run --dry-run``)."""
    from types import SimpleNamespace

    from clad.data.batches import StepBatches
    from clad.data.meta import RunMeta
    from clad.data.splits import data_dims, open_windows, select_splits
    from clad.planners import planner_class
    from clad.training.checkpoint import build_planner
    from clad.training.ddp import DistContext

    ws = open_windows(config.data)
    splits = select_splits(ws, config.data, config.train)
    dims = planner_class(config.method).store_dims(config, data_dims(ws), ws)
    planner = build_planner(config, dims)
    planner.start_from_store(RunMeta.from_store(ws))
    planner.read_store(splits)
    ctx = DistContext(0, 1, 0, torch.device("cpu"))
    state = SimpleNamespace(planner=planner, progress={})
    batches = StepBatches(ws, splits.train, config, ctx)
    try:
        measured = seconds_per_step(SimpleNamespace(config=config, state=state, batches=batches))
    finally:
        batches.close()  # the streamed reader's thread, if one runs
    return {s.name: (s.optim.steps, measured.get(s.name)) for s in planner.stages(config.train)}
