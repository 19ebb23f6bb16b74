"""The paper preset's training steps per second on a GPU: fp32, bf16 autocast and compiled.

    python benchmarks/gpu.py [--planners clad,pdpp,actiondiffusion,kepp,schema] [--steps 20]
        [--budget 240] [--device cuda] [--tiny]

For each planner's validated stage (opened by the loop, as ``benchmarks/train_step.py`` does,
on a CrossTask-size store it builds), three ways: ``fp32`` (``train.amp=false``), ``bf16``
(``train.amp=true``: bfloat16 autocast, the default on CUDA) and ``compiled``
(``train.compile=true``, with bf16). Each row: steps/s over ``--steps`` steps after warm-up
steps (a compiled module compiles in them), the feed's share (time spent getting batches over
the step time) and the peak memory (``torch.cuda.max_memory_allocated``). The baseline in the
same run is each planner's fp32 row (the ratios). Rows left when ``--budget`` seconds have gone
are skipped, named, so one call stays short. Without a GPU it prints "no GPU: skipped" and
exits 0; ``--device cpu --tiny`` runs the same code on the CPU at the tiny preset (bf16 is
CUDA's only; ``compile`` then uses the ``eager`` backend), a smoke test.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import train_step  # noqa: E402  # the store and the opened stage, shared

MODES = ("fp32", "bf16", "compiled")


@dataclass(frozen=True)
class GpuBenchConfig:
    planners: tuple[str, ...] = train_step.PLANNERS
    steps: int = 20  # timed steps per row
    warmup: int = 3  # untimed steps first (compilation happens in them)
    budget: float = 240.0  # seconds; the rows left after it are skipped
    device: str = "cuda"
    tiny: bool = False  # the tiny preset on any device, compile on "eager": a smoke test

    @property
    def preset(self) -> str:
        return "tiny" if self.tiny else "paper"


@dataclass(frozen=True)
class Row:
    method: str
    mode: str
    steps_per_s: float = 0.0
    feed_share: float = 0.0
    peak_bytes: int = 0
    note: str = ""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)  # CUDA calls return before the work is done


def time_mode(config: GpuBenchConfig, method: str, mode: str, url: str, out: Path) -> Row:
    if mode == "bf16" and config.device != "cuda":
        return Row(method, mode, note="bf16 autocast is CUDA's only (train.amp)")
    device = torch.device(config.device)
    opened = train_step.open_stage(method, config.preset, url, out, config.device)
    train = replace(opened.run.config.train, amp=mode != "fp32", compile=mode == "compiled")
    opened.run.config = replace(opened.run.config, train=train)
    if mode == "compiled":
        backend = "eager" if config.tiny else "inductor"
        opened.sr.forward = torch.compile(opened.sr.forward, backend=backend)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for step in range(config.warmup):
        train_step.ours(opened, step)
    _sync(device)
    opened.data_time.clear()
    t0 = time.perf_counter()
    for step in range(config.warmup, config.warmup + config.steps):
        train_step.ours(opened, step)
    _sync(device)
    elapsed = time.perf_counter() - t0
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else 0
    return Row(method, mode, config.steps / elapsed, sum(opened.data_time) / elapsed, peak)


def run(config: GpuBenchConfig) -> list[Row]:
    started, rows = time.perf_counter(), []
    with tempfile.TemporaryDirectory() as tmp:
        url = train_step.build_store(Path(tmp))
        for mode in MODES:  # every planner's fp32 and bf16 before any compiles
            for method in config.planners:
                if time.perf_counter() - started > config.budget:
                    rows.append(
                        Row(method, mode, note=f"skipped: past --budget {config.budget:.0f} s")
                    )
                    continue
                rows.append(time_mode(config, method, mode, url, Path(tmp) / f"{method}_{mode}"))
                gc.collect()  # the row's planner, EMA and optimiser: not in the next row's peak
                if torch.cuda.is_available():
                    torch.cuda.empty_cache()
    return rows


def report(config: GpuBenchConfig, rows: list[Row]) -> None:
    device = torch.device(config.device)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"\n{config.preset} preset, {where}, CrossTask sizes, {config.steps} steps a row "
          f"after {config.warmup}; baseline: each planner's fp32 row")  # fmt: skip
    print(
        f"{'planner':<16} {'mode':<9} {'steps/s':>8} {'x fp32':>7} {'feed %':>7} {'peak MiB':>9}  note"
    )
    base = {r.method: r.steps_per_s for r in rows if r.mode == "fp32"}
    for r in sorted(rows, key=lambda r: (config.planners.index(r.method), MODES.index(r.mode))):
        if not r.steps_per_s:
            print(f"{r.method:<16} {r.mode:<9} {'-':>8} {'-':>7} {'-':>7} {'-':>9}  {r.note}")
            continue
        ratio = r.steps_per_s / base[r.method] if base.get(r.method) else float("nan")
        peak = f"{r.peak_bytes / 2**20:9.0f}" if r.peak_bytes else f"{'-':>9}"
        print(f"{r.method:<16} {r.mode:<9} {r.steps_per_s:8.2f} {ratio:7.2f} "
              f"{100 * r.feed_share:7.2f} {peak}  {r.note}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planners", default=",".join(train_step.PLANNERS))
    parser.add_argument("--steps", type=int, default=GpuBenchConfig.steps)
    parser.add_argument("--warmup", type=int, default=GpuBenchConfig.warmup)
    parser.add_argument("--budget", type=float, default=GpuBenchConfig.budget)
    parser.add_argument("--device", default="cuda", help="cuda, or cpu with --tiny (a smoke test)")
    parser.add_argument("--tiny", action="store_true", help="The tiny preset: seconds, any device.")
    args = parser.parse_args()
    config = GpuBenchConfig(
        tuple(args.planners.split(",")), args.steps, args.warmup, args.budget, args.device,
        args.tiny,
    )  # fmt: skip
    if config.device == "cuda" and not torch.cuda.is_available():
        print("no GPU: skipped (torch sees no CUDA device; --device cpu --tiny runs a smoke test)")
        return
    report(config, run(config))


if __name__ == "__main__":
    main()
