"""Training: the stages a planner declares (``clad.planners``), in order, through one loop.

Every stage is the same loop (:func:`train_stage`) over its own loss, with an EMA, validation
and ``best.pt`` where the stage keeps them; ``last.pt`` every ``checkpoint_every`` steps resumes
a run bitwise (``clad.training.resume``, ``clad.training.ddp``). Its files:
``clad.training.checkpoint.RunDir``. Details: docs/training.md#clad-train.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from clad.config import ConfigError, DataDims, RunConfig, SamplerSpec, to_dict
from clad.config.dry_run import text_warnings
from clad.data.batches import StepBatches
from clad.data.meta import RunMeta
from clad.data.splits import TrainSplits, data_dims, open_windows, select_splits
from clad.data.windows import WindowStore
from clad.evaluation.metrics import mean_accuracy, success_rate
from clad.planners import planner_class
from clad.planners.base import Planner, Stage, TrainWindows
from clad.protocols import epoch_steps
from clad.training import ddp, probe, threads
from clad.training.checkpoint import (
    BEST,
    LAST,
    RunDir,
    build_planner,
    load_checkpoint,
    save_checkpoint,
)
from clad.training.lock import DirectoryLock
from clad.training.loggers import MetricsLog, check_available
from clad.training.parts import EMA, LossWatch, autocast, lr_factor
from clad.training.resume import check_resume, trim_metrics
from clad.versions import code_version
from schemas import StoreError


@dataclass
class TrainResult:
    run_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None  # the best validation SR of the EMA weights
    selected: str  # "best-val" / "best-test-peer" when best.pt exists, else "last"
    best_val_sr: float | None  # --select val: the best validation SR
    progress: dict[str, int]
    is_main: bool = True  # rank 0 (or a single process): the one that reports
    select: str = "val"  # the selection protocol (train.select)
    best_test_sr: float | None = None  # --select test-peer: the best test SR (the peers')


@dataclass
class RunState:
    """What a checkpoint holds, live: the planner, its EMA, steps done, the best validation."""

    planner: Planner
    ema: EMA | None
    progress: dict[str, int]
    # best.pt's {"val_sr", "step"} (--select test-peer: {"test_sr", "test_macc", "step"})
    best: dict[str, float] = field(default_factory=dict)
    resume: dict[str, Any] = field(default_factory=dict)  # optimiser state of a stage under way
    forced: list[str] = field(default_factory=list)  # what --force-resume let differ, so far
    # a stage that selects its own weights (Stage.own_plans): its best scores, step and weights
    stage_best: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class Run:
    """The fixed parts of a run that every stage needs, and its live state."""

    config: RunConfig
    ctx: ddp.DistContext
    dims: DataDims
    meta: RunMeta
    splits: TrainSplits
    batches: StepBatches
    files: RunDir
    log: MetricsLog
    state: RunState
    report: Callable[[str], None]
    lock: DirectoryLock | None = None  # the run directory's writer lock (rank 0 holds it)


@dataclass
class StageRun:
    """One stage under way: what its steps update."""

    stage: Stage
    module: nn.Module  # the planner's submodule it trains
    forward: Callable[..., Any]  # the module, DDP-wrapped and compiled as configured
    params: list[nn.Parameter]
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    watch: LossWatch  # whether the losses are finite, checked every train.check_every steps


def train(
    config: RunConfig,
    *,
    resume: bool = True,
    force_resume: bool = False,
    report: Callable[[str], None] = print,
    wait: float = 0.0,
) -> TrainResult:
    """Train every stage of ``config``'s planner into ``config.out_dir`` (resuming ``last.pt``).

    ``force_resume`` resumes although training fields differ from the saved run's (recorded).
    The run holds its directory's writer lock throughout (``clad.training.lock``): another
    process writing there is waited for up to ``wait`` seconds, then refused.
    """
    check_available(config.train.loggers)  # a missing tracker before any work
    if config.train.threads:
        threads.configure(config.train.threads)
    ctx = ddp.setup(config.train.device)
    run: Run | None = None
    try:
        run = open_run(config, ctx, resume, report, force_resume, wait)
        with run.log:  # every logger closed, marked failed when an exception leaves
            if probe.needs_guard(run):  # a full-size run on a CPU: say how long, and the way out
                for line in probe.guard_lines(run):
                    run.report(line)
            try:
                for stage in run.state.planner.stages(config.train):
                    train_stage(run, stage)
            finally:
                run.batches.close()  # the streamed reader's thread, if one runs
            return finish(run)
    finally:
        if run is not None and run.lock is not None:
            run.lock.release()
        ddp.teardown(ctx)


def open_run(
    config: RunConfig,
    ctx: ddp.DistContext,
    resume: bool,
    report: Callable[[str], None],
    force_resume: bool = False,
    wait: float = 0.0,
) -> Run:
    """Open the data, take the run directory's lock (rank 0, before anything of the directory
    is read), then build or restore the planner, write ``config.json``, print the sizes."""
    torch.manual_seed(config.train.seed)
    ws = open_windows(config.data)
    splits = select_splits(ws, config.data, config.train)
    dims = planner_class(config.method).store_dims(config, data_dims(ws), ws)
    data = RunData(ws, splits, dims, RunMeta.from_store(ws))
    if not config.out_dir:
        raise ConfigError("out_dir: a run needs a directory")
    files = RunDir(Path(config.out_dir))
    lock = None
    if ctx.is_main:  # only rank 0 writes
        lock = DirectoryLock(files.path, f"clad-train --method {config.method}").acquire(wait)
    try:
        state = _initial_state(config, data, files, ctx, resume, force_resume)
        return _start_run(config, ctx, data, files, state, report, lock)
    except BaseException:
        if lock is not None:
            lock.release()
        raise


@dataclass(frozen=True)
class RunData:
    """What a run reads from the store before it touches its directory."""

    ws: WindowStore
    splits: TrainSplits
    dims: DataDims
    meta: RunMeta


def _start_run(
    config: RunConfig,
    ctx: ddp.DistContext,
    data: RunData,
    files: RunDir,
    state: RunState,
    report: Callable[[str], None],
    lock: DirectoryLock | None,
) -> Run:
    """Seed, write ``config.json``, cut ``metrics.jsonl`` back to the checkpoint, print."""
    ws, splits = data.ws, data.splits
    if not _restore_rng(state.resume, ctx):  # a fresh run, or another number of ranks
        ddp.seed_everything(config.train.seed + 7919 * ctx.rank + sum(state.progress.values()))
    if ctx.is_main:
        files.path.mkdir(parents=True, exist_ok=True)
        files.config.write_text(json.dumps(to_dict(config), indent=2) + "\n")
        validated = [s.name for s in state.planner.stages(config.train) if s.validates]
        for metrics in (files.metrics, files.metrics_csv):
            trim_metrics(metrics, state.progress, validated[0] if validated else None)
        for line in ws.stale:
            report(f"warning: training on a stale store (--allow-stale): {line}")
        for line in text_warnings(config, ws.meta.text_encoder, int(ws.meta.text_dim or 0)):
            report(f"warning: {line}")
        if not ws.in_memory and not config.train.shuffle_buffer:
            report(
                "warning: the windows are streamed and a full permutation reads every chunk "
                "every batch; --set train.shuffle_buffer=N reads whole chunks (docs/training.md)"
            )
        report(
            state.planner.parameter_summary()
            + f" | train {len(splits.train)} "
            + _selection(run_splits=splits, select=config.train.select)
            + f" | torch threads {torch.get_num_threads()}"
        )
    report_fn = report if ctx.is_main else (lambda _: None)
    batches = StepBatches(ws, splits.train, config, ctx)
    log = MetricsLog.open(config, files, enabled=ctx.is_main)
    return Run(
        config, ctx, data.dims, data.meta, splits, batches, files, log, state, report_fn, lock
    )


def _selection(run_splits: TrainSplits, select: str) -> str:
    if select == "val":
        return f"val {len(run_splits.val)} windows ({run_splits.val_source} val)"
    if select == "last":
        return "windows (--select last: no selection)"
    return f"windows, selection on {len(run_splits.val_subset)} test windows (--select test-peer)"


def train_stage(run: Run, stage: Stage) -> None:
    """Train one stage from the step it reached to its configured steps."""
    state, train_cfg = run.state, run.config.train
    if stage.before is not None:
        stage.before()
    if stage.ema and state.ema is None:
        state.ema = EMA(
            state.planner, train_cfg.ema_decay, train_cfg.ema_every, train_cfg.ema_start
        )
    start, total = state.progress.get(stage.name, 0), stage.optim.steps
    if start >= total:
        _restore_stage_best(run, stage)  # again on resume: the weights every later stage read
        return
    if stage.prepare is not None:
        averaged = state.ema.model if state.ema is not None else None
        train_rows = run.splits.train
        with autocast(run.config, run.ctx):
            stage.prepare(TrainWindows(lambda: run.batches.in_order(train_rows), averaged))
    sr = _start_stage(run, stage)
    bar = tqdm(
        range(start, total),
        desc=stage.name,
        disable=not run.ctx.is_main,
        initial=start,
        total=total,
        dynamic_ncols=True,
    )
    for step in bar:
        loss, extras = _train_step(run, sr, step)
        sr.scheduler.step()
        state.progress[stage.name] = step + 1
        logged = _after_step(run, sr, step + 1, loss, extras)
        if logged is not None:
            bar.set_postfix(loss=f"{logged:.4g}")
    bar.close()
    sr.module.eval()
    _restore_stage_best(run, stage)


def _start_stage(run: Run, stage: Stage) -> StageRun:
    """The module in train mode, its optimiser and schedule (their state when resuming)."""
    module = run.state.planner.get_submodule(stage.module)
    module.train()
    params = [p for p in module.parameters() if p.requires_grad]
    optim, kernels = stage.optim, run.config.train.optimizer
    optimizer = torch.optim.AdamW(
        params,
        lr=optim.lr,
        weight_decay=optim.weight_decay,
        # foreach: bitwise torch's per-parameter loop (its choice on a CPU); fused: one kernel
        foreach=kernels == "foreach",
        fused=kernels == "fused",
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor(optim))
    if run.state.resume.get("stage") == stage.name:
        optimizer.load_state_dict(run.state.resume["optimizer"])
        scheduler.load_state_dict(run.state.resume["scheduler"])
    forward: Callable[..., Any] = ddp.wrap(module, run.ctx)
    if run.config.train.compile:
        forward = torch.compile(forward)
    watch = LossWatch(stage.name, run.ctx.device)
    return StageRun(stage, module, forward, params, optimizer, scheduler, watch)


def _train_step(run: Run, sr: StageRun, step: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One optimiser step; the loss (detached, on the device: read on logging steps)."""
    batch = run.batches(sr.stage.name, step)
    with autocast(run.config, run.ctx):
        out = sr.stage.loss(sr.forward, batch)
    sr.optimizer.zero_grad(set_to_none=True)
    out.loss.backward()
    if run.config.train.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(sr.params, run.config.train.grad_clip)
    sr.optimizer.step()
    loss = out.loss.detach()
    sr.watch.add(loss, step)
    return loss, out.extras


def _after_step(
    run: Run, sr: StageRun, step: int, loss: torch.Tensor, extras: dict[str, torch.Tensor]
) -> float | None:
    """EMA, logging, validation and the periodic checkpoint after ``step`` steps; the loss
    logged (the mean across ranks), on logging steps."""
    train_cfg, stage, state = run.config.train, sr.stage, run.state
    last_step = step == stage.optim.steps
    logs = step % train_cfg.log_every == 0 or last_step
    saves = step % train_cfg.checkpoint_every == 0 or last_step
    evaluates = step % eval_period(run) == 0 or last_step
    if step % train_cfg.check_every == 0 or logs or saves or evaluates:
        sr.watch.check()  # before anything is logged, saved or validated
    if stage.ema and state.ema is not None:
        state.ema.update(state.planner, stage.module, step)
    if logs:
        lr = float(sr.scheduler.get_last_lr()[0])
        values: dict[str, float] = {"loss": ddp.mean_across(float(loss), run.ctx), "lr": lr}
        values |= {key: float(value) for key, value in extras.items()}
        run.log.write(stage.name, step, values)
        logged: float | None = values["loss"]
    else:
        logged = None
    selects = stage.validates and train_cfg.select != "last"
    if selects and evaluates:
        _validate_and_keep_best(run, sr, step)
    own = stage.own_plans is not None and train_cfg.select == "test-peer"
    if own and evaluates:
        _keep_stage_best(run, sr, step)
    if saves:
        # the optimiser state is kept at a stage's end too, so a run can be extended
        rng = ddp.gather_rng_states(run.ctx)  # every rank takes part
        training = {
            "stage": stage.name,
            "optimizer": sr.optimizer.state_dict(),
            "scheduler": sr.scheduler.state_dict(),
            "rng": rng,  # one state per rank, in rank order
            # where the data order is (recomputed from it on resume: a pure function of it)
            "data": run.batches.state(stage.name, step),
        }
        _save(run, run.files.last, training)
        ddp.barrier(run.ctx)
    return logged


def _validate_and_keep_best(run: Run, sr: StageRun, step: int) -> None:
    if not run.ctx.is_main:
        return
    state = run.state
    values = validate(state.ema.model if state.ema is not None else state.planner, run)
    if run.config.train.select == "test-peer":  # the same metrics, named for the split read
        values = {key.replace("val_", "test_", 1): value for key, value in values.items()}
    run.log.write("val", step, values)
    sr.module.train()
    if _better(values, state.best, run.config.train.select, run.config.train.select_ties):
        key = "test" if run.config.train.select == "test-peer" else "val"
        state.best = {f"{key}_sr": values[f"{key}_sr"], "step": float(step)}
        if key == "test":
            state.best["test_macc"] = values["test_macc"]
        _save(run, run.files.best)


def eval_period(run: Run) -> int:
    """Steps between validations: ``eval_every``, or ``eval_every_epochs`` epochs of the run's
    train windows (SCHEMA validates every epoch)."""
    train = run.config.train
    if train.eval_every_epochs == 0:
        return train.eval_every
    return train.eval_every_epochs * epoch_steps(len(run.splits.train), train.batch_size)


def _keep_stage_best(run: Run, sr: StageRun, step: int) -> None:
    """Score the stage's own plans (Stage.own_plans) on the test subset, as the peer's code does,
    and keep a copy of its averaged weights when they are the best so far."""
    state, stage = run.state, sr.stage
    model = state.ema.model if state.ema is not None else state.planner
    values = validate(model, run, stage.own_plans)
    values = {key.replace("val_", "test_", 1): value for key, value in values.items()}
    run.log.write(f"{stage.name}-select", step, values)
    sr.module.train()
    kept = state.stage_best.get(stage.name, {})
    if _better(values, kept.get("values", {}), "test-peer", run.config.train.select_ties):
        weights = model.get_submodule(stage.module).state_dict()
        state.stage_best[stage.name] = {
            "values": values, "step": step,
            "weights": {key: value.detach().clone() for key, value in weights.items()},
        }  # fmt: skip


def _restore_stage_best(run: Run, stage: Stage) -> None:
    """A stage that selects its own weights ends with its best ones, in the planner and its EMA
    (KEPP's plan model trains on the paths of the selected step model, as in its code)."""
    kept = run.state.stage_best.get(stage.name)
    if kept is None:
        return
    targets = [run.state.planner, *([run.state.ema.model] if run.state.ema is not None else [])]
    for planner in targets:
        planner.get_submodule(stage.module).load_state_dict(kept["weights"])
    values = kept["values"]
    run.report(
        f"{stage.name}: the weights of step {kept['step']} (test SR {values['test_sr']:.1f}, "
        f"mAcc {values['test_macc']:.1f}), selected as the peer's code does"
    )


def _better(values: dict[str, float], best: dict[str, float], select: str, ties: str) -> bool:
    """A higher SR; under test-peer with ``ties = "macc"`` an equal SR unless its mAcc is lower
    too (the peers' save_max breaks ties on its top-1 action accuracy, the later one winning)."""
    if select != "test-peer":
        return values["val_sr"] > best.get("val_sr", -1.0)
    sr, best_sr = values["test_sr"], best.get("test_sr", -1.0)
    if sr > best_sr or ties == "none":
        return sr > best_sr
    return sr == best_sr and values["test_macc"] >= best.get("test_macc", -1.0)


@torch.no_grad()
def validate(
    planner: Planner, run: Run, own_plans: Callable[..., torch.Tensor] | None = None
) -> dict[str, float]:
    """SR / mAcc (and the task accuracy of ĉ) of ``planner`` on the validation subset; with
    ``own_plans``, of the plans it makes instead of ``planner.sample``'s (a stage's own)."""
    planner.eval()
    diffusion = getattr(run.config.model, "diffusion", None)  # SCHEMA samples nothing
    sampler = SamplerSpec(diffusion.sampler, diffusion.sample_steps) if diffusion else SamplerSpec()
    preds, gts, task_hits = [], [], []
    generator = torch.Generator(run.ctx.device).manual_seed(run.config.train.seed)
    for batch in run.batches.in_order(run.splits.val_subset):
        with autocast(run.config, run.ctx):
            if own_plans is not None:
                preds.append(own_plans(planner, batch, sampler, generator).cpu().numpy())
                gts.append(batch.actions.cpu().numpy())
                continue
            plan = planner.sample(batch, sampler, generator)
        preds.append(plan.actions.cpu().numpy())
        gts.append(batch.actions.cpu().numpy())
        if plan.task is not None:
            task_hits.append((plan.task == batch.task).cpu().numpy())
    pred, gt = np.concatenate(preds), np.concatenate(gts)
    values = {"val_sr": success_rate(pred, gt), "val_macc": mean_accuracy(pred, gt)}
    if task_hits:
        values["val_task_acc"] = 100.0 * float(np.concatenate(task_hits).mean())
    return values


def _save(run: Run, path: Path, training: dict[str, Any] | None = None) -> None:
    if not run.ctx.is_main:
        return
    state = run.state
    save_checkpoint(
        path,
        config=run.config,
        dims=run.dims,
        meta=run.meta,
        planner=state.planner,
        progress=state.progress,
        ema=state.ema.model if state.ema is not None else None,
        training={
            **(training or {}),
            "best": dict(state.best),
            "forced": state.forced,
            "stage_best": state.stage_best,
        },  # fmt: skip
    )


def _initial_state(
    config: RunConfig,
    data: RunData,
    files: RunDir,
    ctx: ddp.DistContext,
    resume: bool,
    force_resume: bool,
) -> RunState:
    dims, meta, splits = data.dims, data.meta, data.splits
    if files.last.is_file() and not resume:
        raise StoreError(
            files.last, "the run directory already has a checkpoint (resume it or pick --out)"
        )
    if not files.last.is_file():
        planner = build_planner(config, dims)
        planner.start_from_store(meta)
        planner.read_store(splits)
        planner.to(ctx.device)
        return RunState(planner, None, {})
    loaded = load_checkpoint(files.last, map_location=ctx.device, weights="raw")
    forced = check_resume(files.path, files.last, loaded.config, config, force=force_resume)
    if loaded.meta.store_digest != meta.store_digest:
        raise StoreError(files.last, "was trained on another version of the store", "store_digest")
    ema = None
    if loaded.ema_state is not None:
        train_cfg = config.train
        ema = EMA(loaded.planner, train_cfg.ema_decay, train_cfg.ema_every, train_cfg.ema_start)
        ema.model.load_state_dict(loaded.ema_state)
    training = loaded.training
    best = training.get("best", {})
    forced = [*training.get("forced", []), *forced]
    stage_best = dict(training.get("stage_best", {}))
    return RunState(loaded.planner, ema, loaded.progress, best, training, forced, stage_best)


def _restore_rng(training: dict[str, Any], ctx: ddp.DistContext) -> bool:
    """Every rank takes back its RNG state from the checkpoint; False when it has none."""
    return ddp.restore_rng_state(training.get("rng"), ctx)


def _absolute(store: str) -> str:
    """A local store path made absolute; a URL (``s3://...``) as it is."""
    return store if "://" in store else str(Path(store).resolve())


def finish(run: Run) -> TrainResult:
    """The selected checkpoint, and ``run.json`` saying which and what the run was."""
    state, files, splits = run.state, run.files, run.splits
    has_best = files.best.is_file() and bool(state.best)
    result = TrainResult(
        run_dir=files.path,
        last_checkpoint=files.last,
        best_checkpoint=files.best if has_best else None,
        selected=f"best-{run.config.train.select}" if has_best else "last",
        best_val_sr=state.best.get("val_sr") if has_best else None,
        progress=dict(state.progress),
        is_main=run.ctx.is_main,
        select=run.config.train.select,
        best_test_sr=state.best.get("test_sr") if has_best else None,
    )
    if run.ctx.is_main:
        summary = {
            "method": run.config.method,
            "select": result.select,  # the protocol; "selected": the checkpoint it chose
            "selected": result.selected,
            "checkpoints": {"last": LAST, "best": BEST if has_best else None},
            "best": state.best,
            "progress": result.progress,
            "splits": {
                "train": len(splits.train),
                "val": len(splits.val),
                "val_subset": len(splits.val_subset),
                "val_source": splits.val_source,
            },
            "store": {
                "path": _absolute(run.config.data.store),  # config.json keeps it as given
                "digest": run.meta.store_digest,
                "schema_version": run.meta.schema_version,
                "stale": list(splits.ws.stale),  # trained anyway: data.allow_stale
            },
            "forced_resume": state.forced,  # fields --force-resume let differ
            "world_size": run.ctx.world_size,
            "device": str(run.ctx.device),
            "code": code_version(),  # clad, its git commit (and dirty flag), the dependencies
        }
        files.summary.write_text(json.dumps(summary, indent=2) + "\n")
        best = "" if result.best_val_sr is None else f", best val SR {result.best_val_sr:.1f}"
        if result.best_test_sr is not None:
            best = f", best test SR {result.best_test_sr:.1f} (--select test-peer)"
        run.report(f"done: {result.selected} checkpoint{best}")
    return result
