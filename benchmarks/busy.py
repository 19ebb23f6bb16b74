"""A training step beside a competing busy process: its slowdown against the fair share.

Usage: python benchmarks/busy.py [--preset small] [--steps 20] [--repeat 2]

A CrossTask-size store (``train_step.build_store``) is built once; each measurement is a fresh
process timing ``--steps`` diffusion-stage training steps (forward, backward, AdamW; median
seconds a step after 3 warm-up steps), with batches read as the loop reads them, under one of
two thread policies:

- ``before``: what clad-train did before ``clad.training.threads``: torch's default thread
  count (every core of the machine) and OpenMP's default wait policy (threads spin a while);
- ``clad``: the policy ``clad-train`` now applies (``quiet_waits`` then ``configure``: the
  cores available to the process, threads that sleep when they wait).

Each policy is timed alone and beside C busy processes (one per available core: pure-Python
loops, the other jobs of a shared machine), alternated ``--repeat`` times. With C competitors
on C cores the fair share is half the machine, so the fair slowdown is 2x; the figure is
slowdown / fair (goal <= 1.5).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPIN = "while True: pass"


def child(store: str, preset: str, steps: int, policy: str) -> None:
    """Print the median seconds of a training step under ``policy`` (in a fresh process)."""
    from clad.training import threads

    if policy == "clad":
        threads.quiet_waits()
    import torch

    from clad.config import build_config
    from clad.data.batches import StepBatches
    from clad.data.splits import carve_splits, data_dims, open_windows
    from clad.training import ddp
    from clad.training.checkpoint import build_planner

    if policy == "clad":
        threads.configure()
    base = {"data": {"store": store, "dataset": "toy"}, "out_dir": "x"}
    config = build_config(preset, base=base)
    ws = open_windows(config.data)
    ctx = ddp.DistContext(0, 1, 0, torch.device("cpu"))
    batches = StepBatches(ws, carve_splits(ws, config.data, 0).train, config, ctx)
    model = build_planner(config, data_dims(ws)).model
    model.freeze_vae()
    model.train()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    times = []
    for step in range(steps + 3):
        start = time.perf_counter()
        batch = batches("diffusion", step)
        loss = model(batch.obs, batch.text, batch.task, batch.actions).loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step >= 3:
            times.append(time.perf_counter() - start)
    print(json.dumps({"step_s": statistics.median(times), "threads": torch.get_num_threads()}))


def measure(store: str, args: argparse.Namespace, policy: str, busy: int) -> dict:
    """One child's result, beside ``busy`` spinning processes."""
    env = dict(os.environ)
    for key in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "KMP_BLOCKTIME", "MKL_NUM_THREADS"):
        env.pop(key, None)  # each policy chooses from scratch
    hogs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(busy)]
    try:
        time.sleep(0.5 if busy else 0)  # the competitors are running before the first step
        out = subprocess.run(
            [sys.executable, __file__, "--child", policy, "--store", store,
             "--preset", args.preset, "--steps", str(args.steps)],
            env=env, check=True, capture_output=True, text=True,
        ).stdout  # fmt: skip
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--store", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.store, args.preset, args.steps, args.child)
        return
    sys.path.insert(0, str(HERE))
    from train_step import build_store

    from clad.training.threads import available_cores

    cores = available_cores()
    results: dict[tuple[str, int], list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        store = build_store(Path(tmp))
        for _ in range(args.repeat):
            for policy in ("before", "clad"):
                for busy in (0, cores):
                    results.setdefault((policy, busy), []).append(
                        measure(store, args, policy, busy)
                    )
    report(results, cores, args)


def report(results: dict[tuple[str, int], list[dict]], cores: int, args) -> None:
    fair = 2.0  # C competitors on C cores: half the machine
    print(
        f"\n{args.preset} preset, diffusion step, {cores} cores available, {os.cpu_count()} on the "
        f"machine, load {os.getloadavg()[0]:.1f} at the end; medians of {args.repeat} runs"
    )
    print(
        f"{'policy':8s} {'threads':>7s} {'alone s':>8s} {'busy s':>8s} {'slowdown':>8s} {'/ fair':>7s}"
    )
    figures = {}
    for policy in ("before", "clad"):
        alone = statistics.median(r["step_s"] for r in results[policy, 0])
        busy = statistics.median(r["step_s"] for r in results[policy, cores])
        figures[policy] = busy / alone / fair
        threads = results[policy, 0][0]["threads"]
        print(f"{policy:8s} {threads:7d} {alone:8.3f} {busy:8.3f} {busy / alone:7.2f}x "
              f"{figures[policy]:6.2f}x")  # fmt: skip
    ok = figures["clad"] <= 1.5
    print(f"{'PASS' if ok else 'FAIL'}  slowdown beside {cores} busy processes <= 1.5x the fair "
          f"share: {figures['clad']:.2f}x (before: {figures['before']:.2f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
