"""Training: the VAE first, then the task classifier, then the diffusion model on the frozen VAE.

Each stage is the same loop (:func:`run_stage`) over its own loss: AdamW with linear warm-up and
step decay, gradient clipping, bfloat16 autocast on CUDA, DDP under torchrun. The diffusion stage
also keeps an EMA of the weights, checks the EMA's validation SR (DDIM sampling on a fixed
subset) and keeps the best as ``best.pt``. ``last.pt`` is written every ``checkpoint_every``
steps and at each stage's end; a run started again on the same directory resumes from it.
Batches are a pure function of (seed, stage, step), so a resumed run sees the data it would have;
``last.pt`` keeps every rank's RNG state, so it draws the noise it would have too (``clad.ddp``),
and ``metrics.jsonl`` is cut back to the checkpoint (``clad.resume``). A run directory holds one
run: resuming with another config is refused unless forced (``clad.resume.check_resume``).

Run directory: ``config.json``, ``metrics.jsonl``, ``checkpoints/{last,best}.pt``, ``run.json``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from clad import ddp
from clad.batches import StepBatches
from clad.checkpoint import RunMeta, build_modules, load_checkpoint, save_checkpoint
from clad.classifier import TaskClassifier
from clad.config import ConfigError, DataDims, RunConfig, StageConfig, to_dict
from clad.metrics import mean_accuracy, success_rate
from clad.model import CLAD, parameter_count
from clad.resume import check_resume, trim_metrics
from clad.splits import TrainSplits, carve_splits, data_dims, open_windows
from clad.train_parts import EMA, STAGES, MetricsLog, autocast, lr_factor
from schemas import StoreError

LAST, BEST = "last.pt", "best.pt"


@dataclass
class TrainResult:
    run_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None  # the best validation SR of the EMA weights
    selected: str  # "best-val" when best.pt exists, else "last"
    best_val_sr: float | None
    progress: dict[str, int]
    is_main: bool = True  # rank 0 (or a single process): the one that reports


@dataclass
class RunState:
    """What a checkpoint holds, live: the modules, the EMA, steps done, the best validation."""

    model: CLAD
    classifier: TaskClassifier
    ema: EMA | None
    progress: dict[str, int]
    best: dict[str, float] = field(default_factory=dict)  # {"val_sr", "step"} of best.pt
    resume: dict[str, Any] = field(default_factory=dict)  # optimiser state of a stage under way
    forced: list[str] = field(default_factory=list)  # what --force-resume let differ, so far


# Each loss also returns detached scalar tensors to log. They become floats on logging steps
# only: a float() every step would wait for the GPU between the forward and the backward pass.
Extras = dict[str, torch.Tensor]


def vae_loss(module: nn.Module, batch: Any) -> tuple[torch.Tensor, Extras]:
    out = module(batch.obs, batch.text)
    return out.loss, {"reconstruction": out.reconstruction, "kl": out.kl}


def classifier_loss(module: nn.Module, batch: Any) -> tuple[torch.Tensor, Extras]:
    logits = module(batch.obs)
    accuracy = (logits.argmax(-1) == batch.task).float().mean()
    return F.cross_entropy(logits.float(), batch.task), {"accuracy": accuracy}


def diffusion_loss(module: nn.Module, batch: Any) -> tuple[torch.Tensor, Extras]:
    out = module(batch.obs, batch.text, batch.task, batch.actions)
    return out.loss, {"action_error": out.action_error}


LOSSES = {"vae": vae_loss, "classifier": classifier_loss, "diffusion": diffusion_loss}


@dataclass
class Trainer:
    """The fixed parts of a run that every stage needs."""

    config: RunConfig
    ctx: ddp.DistContext
    dims: DataDims
    meta: RunMeta
    splits: TrainSplits
    batches: StepBatches
    run_dir: Path
    log: MetricsLog
    state: RunState
    report: Callable[[str], None]

    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / "checkpoints"

    def stage_module(self, stage: str) -> nn.Module:
        if stage == "vae":
            assert self.state.model.vae is not None
            return self.state.model.vae
        return self.state.classifier if stage == "classifier" else self.state.model

    def save(
        self, name: str, training: dict[str, Any] | None = None, weights: str = "both"
    ) -> None:
        if not self.ctx.is_main:
            return
        state = self.state
        save_checkpoint(
            self.checkpoint_dir / name,
            config=self.config,
            dims=self.dims,
            meta=self.meta,
            model=state.model,
            classifier=state.classifier,
            progress=state.progress,
            ema=state.ema.model if state.ema is not None else None,
            training={**(training or {}), "best": dict(state.best), "forced": state.forced},
        )

    def validate(self) -> dict[str, float]:
        """SR / mAcc of the EMA weights with the predicted task, on the validation subset."""
        model = self.state.ema.model if self.state.ema is not None else self.state.model
        return validate(model, self.state.classifier, self.splits.val_subset, self)


@torch.no_grad()
def validate(model: CLAD, classifier: TaskClassifier, indices: np.ndarray, tr: Trainer) -> dict:
    model.eval()
    classifier.eval()
    diffusion = tr.config.model.diffusion
    preds, gts, task_hits = [], [], []
    generator = torch.Generator(tr.ctx.device).manual_seed(tr.config.train.seed)
    for batch in tr.batches.in_order(indices):
        with autocast(tr.config, tr.ctx):
            task_hat = classifier.predict(batch.obs)
            plan = model.sample(
                batch.obs,
                batch.text,
                task_hat,
                diffusion.sampler,
                diffusion.sample_steps,
                generator,
            )
        preds.append(plan.actions.cpu().numpy())
        gts.append(batch.actions.cpu().numpy())
        task_hits.append((task_hat == batch.task).cpu().numpy())
    pred, gt = np.concatenate(preds), np.concatenate(gts)
    return {
        "val_sr": success_rate(pred, gt),
        "val_macc": mean_accuracy(pred, gt),
        "val_task_acc": 100.0 * float(np.concatenate(task_hits).mean()),
    }


def run_stage(tr: Trainer, stage: str) -> None:
    """Train one stage from the step it reached to its configured steps."""
    stage_cfg: StageConfig = getattr(tr.config.train, stage)
    start = tr.state.progress.get(stage, 0)
    if start >= stage_cfg.steps:
        return
    module = tr.stage_module(stage)
    module.train()
    params = [p for p in module.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=stage_cfg.lr, weight_decay=stage_cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor(stage_cfg))
    if tr.state.resume.get("stage") == stage:
        optimizer.load_state_dict(tr.state.resume["optimizer"])
        scheduler.load_state_dict(tr.state.resume["scheduler"])
    forward = ddp.wrap(module, tr.ctx)
    if tr.config.train.compile:
        forward = torch.compile(forward)
    bar = tqdm(
        range(start, stage_cfg.steps),
        desc=stage,
        disable=not tr.ctx.is_main,
        initial=start,
        total=stage_cfg.steps,
        dynamic_ncols=True,
    )
    for step in bar:
        loss, extra = _train_step(tr, stage, step, forward, params, optimizer)
        scheduler.step()
        tr.state.progress[stage] = step + 1
        _after_step(tr, stage, step + 1, loss, extra, optimizer, scheduler, bar)
    bar.close()
    module.eval()


def _train_step(tr, stage, step, forward, params, optimizer) -> tuple[float, Extras]:
    batch = tr.batches(stage, step)
    with autocast(tr.config, tr.ctx):
        loss, extra = LOSSES[stage](forward, batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if tr.config.train.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, tr.config.train.grad_clip)
    optimizer.step()
    value = float(loss.detach())
    if not math.isfinite(value):
        raise FloatingPointError(f"{stage} step {step}: loss is {value}")
    return value, extra


def _after_step(tr, stage, step, loss, extra, optimizer, scheduler, bar) -> None:
    """EMA, logging, periodic checkpoint and (diffusion) validation after ``step`` steps."""
    train_cfg, total = tr.config.train, getattr(tr.config.train, stage).steps
    if stage == "diffusion" and tr.state.ema is not None:
        tr.state.ema.update(tr.state.model, step)
    if step % train_cfg.log_every == 0 or step == total:
        values = {"loss": ddp.mean_across(loss, tr.ctx), "lr": scheduler.get_last_lr()[0]}
        values |= {key: float(value) for key, value in extra.items()}
        tr.log.write(stage, step, values)
        bar.set_postfix(loss=f"{values['loss']:.4g}")
    if stage == "diffusion" and (step % train_cfg.eval_every == 0 or step == total):
        _validate_and_keep_best(tr, step)
    if step % train_cfg.checkpoint_every == 0 or step == total:
        # the optimiser state is kept at a stage's end too, so a run can be extended
        rng = ddp.gather_rng_states(tr.ctx)  # every rank takes part
        tr.save(LAST, _training_state(stage, optimizer, scheduler, rng))
        ddp.barrier(tr.ctx)


def _validate_and_keep_best(tr: Trainer, step: int) -> None:
    if not tr.ctx.is_main:
        return
    values = tr.validate()
    tr.log.write("val", step, values)
    tr.state.model.train()
    if values["val_sr"] > tr.state.best.get("val_sr", -1.0):
        tr.state.best = {"val_sr": values["val_sr"], "step": float(step)}
        tr.save(BEST)


def _training_state(stage: str, optimizer, scheduler, rng) -> dict[str, Any]:
    return {
        "stage": stage,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": rng,  # one state per rank, in rank order
    }


def train(
    config: RunConfig,
    *,
    resume: bool = True,
    force_resume: bool = False,
    report: Callable[[str], None] = print,
) -> TrainResult:
    """Train all stages of ``config`` into ``config.out_dir`` (resuming from ``last.pt``).

    ``force_resume`` resumes although training fields differ from the saved run's (recorded).
    """
    ctx = ddp.setup(config.train.device)
    try:
        tr = prepare(config, ctx, resume, report, force_resume)
        for stage in STAGES:
            if stage == "vae" and tr.state.model.vae is None:
                continue
            if stage == "diffusion":
                _start_diffusion(tr)
            run_stage(tr, stage)
        return _finish(tr)
    finally:
        ddp.teardown(ctx)


def prepare(
    config: RunConfig,
    ctx: ddp.DistContext,
    resume: bool,
    report: Callable[[str], None],
    force_resume: bool = False,
) -> Trainer:
    """Open the data, build or restore the modules, write ``config.json``, print the sizes."""
    torch.manual_seed(config.train.seed)
    ws = open_windows(config.data)
    splits = carve_splits(ws, config.data, config.train.val_windows)
    dims, meta = data_dims(ws), RunMeta.from_store(ws)
    if not config.out_dir:
        raise ConfigError("out_dir: a run needs a directory")
    run_dir = Path(config.out_dir)
    state = _initial_state(config, dims, meta, run_dir, ctx, resume, force_resume)
    if not _restore_rng(state.resume, ctx):  # a fresh run, or another number of ranks
        ddp.seed_everything(config.train.seed + 7919 * ctx.rank + sum(state.progress.values()))
    if ctx.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(to_dict(config), indent=2) + "\n")
        trim_metrics(run_dir / "metrics.jsonl", state.progress)
        for line in ws.stale:
            report(f"warning: training on a stale store (--allow-stale): {line}")
        report(
            _sizes_line(state) + f" | train {len(splits.train)} val {len(splits.val)} "
            f"windows ({splits.val_source} val)"
        )
    report_fn = report if ctx.is_main else (lambda _: None)
    batches = StepBatches(ws, splits.train, config, ctx)
    log = MetricsLog(run_dir, enabled=ctx.is_main)
    return Trainer(config, ctx, dims, meta, splits, batches, run_dir, log, state, report_fn)


def _sizes_line(state: RunState) -> str:
    model = state.model
    diffusion = parameter_count(model.unet) + parameter_count(model.constraint)
    parts = [
        f"VAE {_count(parameter_count(model.vae)) if model.vae is not None else 'none'}",
        f"classifier {_count(parameter_count(state.classifier))}",
        f"diffusion model {_count(diffusion)} (U-Net {_count(parameter_count(model.unet))})",
    ]
    return "parameters: " + ", ".join(parts)


def _count(n: int) -> str:
    return f"{n / 1e6:.2f} M" if n >= 100_000 else f"{n / 1e3:.1f} k"


def _initial_state(
    config: RunConfig,
    dims: DataDims,
    meta: RunMeta,
    run_dir: Path,
    ctx: ddp.DistContext,
    resume: bool,
    force_resume: bool,
) -> RunState:
    last = run_dir / "checkpoints" / LAST
    if last.is_file() and not resume:
        raise StoreError(
            last, "the run directory already has a checkpoint (resume it or pick --out)"
        )
    if not last.is_file():
        model, classifier = build_modules(config, dims)
        if model.vae is not None:
            model.vae.set_normalization(meta.normalization())
        model.to(ctx.device), classifier.to(ctx.device)
        return RunState(model, classifier, None, {})
    loaded = load_checkpoint(last, map_location=ctx.device, weights="raw")
    forced = check_resume(run_dir, last, loaded.config, config, force=force_resume)
    if loaded.meta.store_digest != meta.store_digest:
        raise StoreError(last, "was trained on another version of the store", "store_digest")
    ema = None
    if loaded.ema_state is not None:
        ema = EMA(
            loaded.model, config.train.ema_decay, config.train.ema_every, config.train.ema_start
        )
        ema.model.load_state_dict(loaded.ema_state)
    training = loaded.training
    best = training.get("best", {})
    forced = [*training.get("forced", []), *forced]
    return RunState(loaded.model, loaded.classifier, ema, loaded.progress, best, training, forced)


def _restore_rng(training: dict[str, Any], ctx: ddp.DistContext) -> bool:
    """Every rank takes back its RNG state from the checkpoint; False when it has none."""
    if "rng_cpu" in training and not ctx.distributed:  # single-process, before per-rank states
        torch.set_rng_state(training["rng_cpu"].cpu())
        return True
    return ddp.restore_rng_state(training.get("rng"), ctx)


def _start_diffusion(tr: Trainer) -> None:
    state, train_cfg = tr.state, tr.config.train
    state.model.freeze_vae()
    if state.ema is None:
        state.ema = EMA(state.model, train_cfg.ema_decay, train_cfg.ema_every, train_cfg.ema_start)


def _finish(tr: Trainer) -> TrainResult:
    best = tr.checkpoint_dir / BEST
    has_best = best.is_file() and bool(tr.state.best)
    result = TrainResult(
        run_dir=tr.run_dir,
        last_checkpoint=tr.checkpoint_dir / LAST,
        best_checkpoint=best if has_best else None,
        selected="best-val" if has_best else "last",
        best_val_sr=tr.state.best.get("val_sr") if has_best else None,
        progress=dict(tr.state.progress),
        is_main=tr.ctx.is_main,
    )
    if tr.ctx.is_main:
        summary = {
            "selected": result.selected,
            "checkpoints": {"last": LAST, "best": BEST if has_best else None},
            "best": tr.state.best,
            "progress": result.progress,
            "splits": {
                "train": len(tr.splits.train),
                "val": len(tr.splits.val),
                "val_subset": len(tr.splits.val_subset),
                "val_source": tr.splits.val_source,
            },
            "store": {
                "digest": tr.meta.store_digest,
                "schema_version": tr.meta.schema_version,
                "stale": list(tr.splits.ws.stale),  # trained anyway: data.allow_stale
            },
            "forced_resume": tr.state.forced,  # fields --force-resume let differ
            "world_size": tr.ctx.world_size,
            "device": str(tr.ctx.device),
        }
        (tr.run_dir / "run.json").write_text(json.dumps(summary, indent=2) + "\n")
        best = "" if result.best_val_sr is None else f", best val SR {result.best_val_sr:.1f}"
        tr.report(f"done: {result.selected} checkpoint{best}")
    return result
