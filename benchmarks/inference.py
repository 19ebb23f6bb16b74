"""Evaluation speed: every sampling seed of a batch in one call against one call per seed, the
training step's forward rate, and a cell's evaluation time against its training time.

Usage: python benchmarks/inference.py [--run RUN_DIR] [--store S] [--windows 0] [--seeds 3]
       [--cell-steps 1000] [--ddim-steps 10] [--batch-size 256] [--repeat 3] [--device auto]

Without ``--run`` it builds a CrossTask-size store (A = 105, O = 1536, Dt = 512) and trains a
few steps of the demo's CLAD (the ``small`` preset) on it: the speed does not depend on the
weights. On the run's test windows, with the classifier's ĉ and the same seeds:

1. ``clad-eval``'s plans (``labelled_plans``) with every seed of a batch in one call
   (``Planner.sample_seeds``) against one call per seed (the path before it, measured in the same
   run, the two alternated ``--repeat`` times; medians), in windows x seeds per second, and
   whether they gave the same plans (they must);
2. the training step of the diffusion stage at the run's batch size: its forward alone and the
   whole step (forward, backward, AdamW), in windows per second;
3. a cell (``--cell-steps`` diffusion steps, the demo's 1000, against ``--seeds`` sampling seeds
   of all the test windows): evaluation time / training time (goal <= 0.2). Training counts the
   diffusion stage only, so the ratio is an upper bound;
4. DDPM (all N steps) against DDIM (``--ddim-steps``): plans/s, SR, mAcc, same plans, seed 0.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from clad.config import SamplerSpec, build_config
from clad.evaluation.evaluate import (
    EvalConfig,
    EvalWindows,
    ModelRun,
    labelled_plans,
    load_runs,
)
from clad.evaluation.metrics import mean_accuracy, success_rate
from clad.training.checkpoint import resolve_device

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _subset(windows: EvalWindows, n: int) -> EvalWindows:
    """The first ``n`` windows (all when ``n`` is 0 or more than there are)."""
    n = len(windows) if n <= 0 else min(n, len(windows))
    batch = windows.batch
    part = type(batch)(
        *(t[:n] for t in (batch.obs, batch.text, batch.actions, batch.task, batch.index))
    )
    return EvalWindows(windows.store, part, windows.actions[:n], windows.task[:n])


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _once(run: ModelRun, windows: EvalWindows, config: EvalConfig, device: str):
    """(seconds, plans per seed) of one ``labelled_plans`` pass."""
    _sync(device)
    start = time.perf_counter()
    plans = labelled_plans(run, windows, config, device)[""]
    _sync(device)
    return time.perf_counter() - start, plans


def seed_batching(
    run: ModelRun, windows: EvalWindows, config: EvalConfig, device: str, repeat: int
):
    """Median seconds of a pass per ``call_rows``: one seed per call (the path before), every
    seed in one call, clad-eval's default; alternated. And whether all gave the same plans."""
    size = config.batch_size
    paths = {"one": size, "all": size * config.seeds, "auto": 0}
    labelled_plans(run, _subset(windows, size), config, device)  # warm-up
    times: dict[str, list[float]] = {name: [] for name in paths}
    plans = {}
    names = list(paths)
    for round_ in range(repeat):  # each path first in turn: no place in the round favours one
        for name in names[round_ % 3 :] + names[: round_ % 3]:
            seconds, plans[name] = _once(
                run, windows, replace(config, call_rows=paths[name]), device
            )
            times[name].append(seconds)
    same = all(np.array_equal(plans[n][s], plans["one"][s]) for n in paths for s in plans["one"])
    return {name: statistics.median(t) for name, t in times.items()}, same


def training_rates(run: ModelRun, store: str, device: str, repeat: int) -> tuple[float, float]:
    """Windows/s of the diffusion stage's training forward alone, and of its whole step, at the
    run's batch size, with batches read as the loop reads them."""
    from clad.data.batches import StepBatches
    from clad.data.splits import carve_splits, open_windows
    from clad.training import ddp
    from clad.training.checkpoint import build_planner

    config = run.loaded.config
    config = replace(config, data=replace(config.data, store=store))
    ws = open_windows(config.data)
    ctx = ddp.DistContext(0, 1, 0, torch.device(device))
    batches = StepBatches(ws, carve_splits(ws, config.data, 0).train, config, ctx)
    module = build_planner(config, run.loaded.dims).to(device).get_submodule("model")
    module.train()
    optimizer = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    forward, step = [], []
    for k in range(repeat + 1):  # the first warms up
        batch = batches("diffusion", k)
        _sync(device)
        t0 = time.perf_counter()
        loss = _loss(module, batch)
        _sync(device)
        t1 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        _sync(device)
        if k:
            forward.append(t1 - t0)
            step.append(time.perf_counter() - t0)
    size = batches.batch_size
    return size / statistics.median(forward), size / statistics.median(step)


def _loss(module: torch.nn.Module, batch) -> torch.Tensor:
    """The diffusion stage's loss of CLAD / PDPP (text in) or ActionDiffusion (no text)."""
    try:
        return module(batch.obs, batch.text, batch.task, batch.actions).loss
    except TypeError:
        return module(batch.obs, batch.task, batch.actions).loss


def samplers(run: ModelRun, windows: EvalWindows, base: EvalConfig, device: str, steps: int):
    n_steps = run.loaded.config.model.diffusion.n_steps
    rows = []
    for spec in (SamplerSpec("ddpm"), SamplerSpec("ddim", steps)):
        config = replace(base, sampler=spec, seeds=1)
        labelled_plans(run, _subset(windows, config.batch_size), config, device)  # warm-up
        seconds, plans = _once(run, windows, config, device)
        rows.append((spec.label(n_steps), seconds, plans[0]))
    return rows


def demo_run(root: Path) -> str:
    """A CLAD run of the demo's size (``small``), a few steps, on a CrossTask-size store."""
    from train_step import build_store

    from clad.training.loop import train

    store = build_store(root, n_videos=60, per_video=40, test_every=3)
    base = {"data": {"store": store, "dataset": "toy"}, "out_dir": str(root / "run")}
    steps = ("train.vae.steps=2", "train.classifier.steps=2", "train.diffusion.steps=2")
    config = build_config("small", overrides=("train.device=cpu", *steps), base=base)
    train(config, report=lambda _: None)
    return str(root / "run")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None, help="a clad-train run directory [default: built]")
    parser.add_argument("--store", default=None, help="store [default: the run's]")
    parser.add_argument("--windows", type=int, default=0, help="test windows (0: all)")
    parser.add_argument("--seeds", type=int, default=3, help="sampling seeds (the demo's 3)")
    parser.add_argument("--cell-steps", type=int, default=1000, help="diffusion steps of a cell")
    parser.add_argument("--ddim-steps", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.run or demo_run(Path(tmp))
        report(args, run_dir)


def report(args: argparse.Namespace, run_dir: str) -> None:
    device = resolve_device(args.device)
    sampler = SamplerSpec("ddim", args.ddim_steps)
    base = EvalConfig(
        runs=(run_dir,), seeds=args.seeds, sampler=sampler, batch_size=args.batch_size,
        out_dir=None,
    )  # fmt: skip
    (run,) = load_runs(base, device)
    meta, store = run.loaded.meta, args.store or run.loaded.config.data.store
    windows = _subset(
        EvalWindows.open(store, meta.dataset, meta.setting, run.horizon, "test"), args.windows
    )
    times, same = seed_batching(run, windows, base, device, args.repeat)
    alone, together = times["one"], times["auto"]
    forward_rate, step_rate = training_rates(run, store, device, args.repeat)
    n, seeds = len(windows), args.seeds
    print(
        f"{run.method} T={run.horizon}, {n} test windows x {seeds} seeds, {sampler.label(10**6)}, "
        f"batch {args.batch_size}, {device}, torch threads {torch.get_num_threads()}, "
        f"load {os.getloadavg()[0]:.1f}; medians of {args.repeat}, alternated"
    )
    print(f"{'path':44s} {'windows x seeds/s':>18s} {'x per-seed':>10s} {'/ train fwd':>11s}")
    nfe = args.ddim_steps  # network calls per plan
    for name, seconds in (
        ("one call per seed (the path before)", times["one"]),
        (f"every seed in one call ({args.batch_size * seeds} rows)", times["all"]),
        ("clad-eval's default (call_rows auto)", times["auto"]),
    ):
        rate = n * seeds / seconds
        print(f"{name:44s} {rate:18,.1f} {alone / seconds:10.2f} {rate * nfe / forward_rate:11.2f}")
    print(f"{'training forward (diffusion stage)':44s} {forward_rate:18,.1f}")
    print(f"{'training step (forward, backward, AdamW)':44s} {step_rate:18,.1f}")
    print(f"same plans every way: {same}  (/ train fwd: network calls/s against training's)")
    train_s = args.cell_steps * run.loaded.config.train.batch_size / step_rate
    ratio = together / train_s
    print(
        f"cell: evaluation {together:.1f} s / training {train_s:.1f} s "
        f"({args.cell_steps} diffusion steps) = {ratio:.3f} (before: {alone / train_s:.3f})"
    )
    print(f"{'PASS' if ratio <= 0.2 else 'FAIL'}  evaluation <= 0.2x the training of its cell")
    print("\n| sampler | plans/s | speed-up vs DDPM | SR | mAcc | same plan as DDPM |")
    print("|---|---:|---:|---:|---:|---:|")
    rows = samplers(run, windows, base, device, args.ddim_steps)
    gt, ddpm_seconds, ddpm_plans = windows.actions, rows[0][1], rows[0][2]
    for label, seconds, plans in rows:
        same_plan = 100.0 * float(np.all(plans == ddpm_plans, axis=1).mean())
        print(
            f"| {label} | {len(gt) / seconds:,.1f} | {ddpm_seconds / seconds:.1f}x "
            f"| {success_rate(plans, gt):.2f} | {mean_accuracy(plans, gt):.2f} | {same_plan:.1f} % |"
        )


if __name__ == "__main__":
    main()
