"""Planning speed of DDIM (few steps) against DDPM (all N steps), and what it costs in SR.

Usage: python benchmarks/inference.py --run RUN_DIR [--store S] [--windows 1024]
       [--ddim-steps 10] [--batch-size 256] [--repeat 3] [--device auto]

On the same test windows of one trained run (its store, or ``--store``), with the classifier's
ĉ and the same seed: plans per second of each sampler (median of ``--repeat`` timed passes
after one warm-up batch), the ratio against DDPM measured in the same run, SR and mAcc, and how
many windows get the same plan from both. The first table row is the baseline (DDPM).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np
import torch

from clad.config import SamplerSpec
from clad.evaluation.evaluate import EvalConfig, EvalWindows, labelled_plans, load_runs
from clad.evaluation.metrics import mean_accuracy, success_rate
from clad.training.checkpoint import resolve_device


def _subset(windows: EvalWindows, n: int) -> EvalWindows:
    """The first ``n`` windows (all when ``n`` is 0 or more than there are)."""
    n = len(windows) if n <= 0 else min(n, len(windows))
    batch = windows.batch
    part = type(batch)(
        *(t[:n] for t in (batch.obs, batch.text, batch.actions, batch.task, batch.index))
    )
    return EvalWindows(windows.store, part, windows.actions[:n], windows.task[:n])


def _timed(run, windows: EvalWindows, config: EvalConfig, device: str, repeat: int):
    """(median seconds of one pass, the plans of seed 0)."""
    labelled_plans(run, _subset(windows, config.batch_size), config, device)  # warm-up
    times, plans = [], None
    for _ in range(repeat):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        plans = labelled_plans(run, windows, config, device)[""][0]
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times), plans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a clad-train run directory")
    parser.add_argument("--store", default=None, help="store [default: the run's]")
    parser.add_argument("--windows", type=int, default=1024, help="test windows (0: all)")
    parser.add_argument("--ddim-steps", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()

    device = resolve_device(args.device)
    base = EvalConfig(runs=(args.run,), seeds=1, batch_size=args.batch_size, out_dir=None)
    (run,) = load_runs(base, device)
    meta, store = run.loaded.meta, args.store or run.loaded.config.data.store
    windows = _subset(
        EvalWindows.open(store, meta.dataset, meta.setting, run.horizon, "test"), args.windows
    )
    n_steps = run.loaded.config.model.diffusion.n_steps
    rows = []
    for spec in (SamplerSpec("ddpm"), SamplerSpec("ddim", args.ddim_steps)):
        seconds, plans = _timed(run, windows, replace(base, sampler=spec), device, args.repeat)
        rows.append((spec.label(n_steps), seconds, plans))

    gt = windows.actions
    ddpm_seconds, ddpm_plans = rows[0][1], rows[0][2]
    print(
        f"{run.method} T={run.horizon} on {len(gt)} test windows, {device}, batch {args.batch_size}"
    )
    print("| sampler | plans/s | speed-up vs DDPM | SR | mAcc | same plan as DDPM |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, seconds, plans in rows:
        same = 100.0 * float(np.all(plans == ddpm_plans, axis=1).mean())
        print(
            f"| {label} | {len(gt) / seconds:,.1f} | {ddpm_seconds / seconds:.1f}x "
            f"| {success_rate(plans, gt):.2f} | {mean_accuracy(plans, gt):.2f} | {same:.1f} % |"
        )
    diff = success_rate(rows[1][2], gt) - success_rate(ddpm_plans, gt)
    print(f"SR difference ({rows[1][0]} - {rows[0][0]}): {diff:+.2f} points (seed 0)")


if __name__ == "__main__":
    main()
