"""Forward + backward step time of each preset on the CPU, and the share spent waiting for data.

Builds a windows store of CrossTask's action and feature sizes (A = 105, O = 1536, Dt = 512;
C = 2) in a temporary directory through the real writers, then times diffusion-stage training
steps of each preset (batches read by ``StepBatches`` exactly as ``clad.training.loop`` reads them). The baseline is the
``pdpp`` preset's step, measured in the same run. The data share must stay under 5 %.

    python benchmarks/train_step.py [--steps 5] [--presets tiny,small,pdpp,paper]

The default leaves out paper (tens of seconds a step on a small CPU).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def build_store(root: Path, n_videos: int = 40, per_video: int = 40, test_every: int = 0) -> str:
    """CrossTask-size windows (T = 3): every 5th video val, every ``test_every``-th test."""
    import materialise_helpers as mh  # tiny real writers, here at CrossTask's sizes

    from pipeline.stages.materialise import materialise_windows
    from pipeline.store import Store

    mh.DIM, mh.N_ACTIONS, mh.TEXT_DIM = 512, 105, 512
    lengths = [60 + i for i in range(n_videos)]
    splits = ["train" if i % 5 else "val" for i in range(n_videos)]
    if test_every:
        splits = ["test" if i % test_every == 1 else s for i, s in enumerate(splits)]
    store = Store(root / "bench.zarr")
    mh.write_base(store, lengths, splits, n_actions=105)
    mh.write_features(store, lengths)
    mh.write_windows(store, lengths, splits, per_video, 3)
    mh.write_text(store, root)
    materialise_windows(store, mh.DATASET, "kepp", 3)
    return str(root / "bench.zarr")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)  # CUDA calls return before the work is done


def time_preset(name: str, url: str, steps: int, device: torch.device) -> tuple[float, float]:
    """(seconds per step, fraction of the step spent getting the batch)."""
    from clad.config import build_config
    from clad.data.batches import StepBatches
    from clad.data.splits import carve_splits, data_dims, open_windows
    from clad.training import ddp

    config = build_config(name, base={"data": {"store": url, "dataset": "toy"}, "out_dir": "x"})
    ws = open_windows(config.data)
    ctx = ddp.DistContext(0, 1, 0, device)
    batches = StepBatches(ws, carve_splits(ws, config.data, 0).train, config, ctx)
    from clad.training.checkpoint import build_planner

    model = build_planner(config, data_dims(ws)).model  # the diffusion model (CLAD or PDPP)
    model.to(device)
    model.freeze_vae()
    model.train()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    data_time = step_time = 0.0
    for step in range(steps + 1):  # step 0 warms up
        _sync(device)
        t0 = time.perf_counter()
        batch = batches("diffusion", step)  # on ctx.device already
        _sync(device)
        t1 = time.perf_counter()
        loss = model(batch.obs, batch.text, batch.task, batch.actions).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        _sync(device)
        t2 = time.perf_counter()
        if step:
            data_time += t1 - t0
            step_time += t2 - t0
    return step_time / steps, data_time / step_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--presets", default="tiny,small,pdpp")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (a GPU's steps/s)")
    args = parser.parse_args()
    device = torch.device(args.device)
    names = args.presets.split(",")
    if "pdpp" not in names:
        names.append("pdpp")
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        url = build_store(Path(tmp))
        rows = {name: time_preset(name, url, args.steps, device) for name in names}
    base = rows["pdpp"][0]
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"\ntrain step (diffusion stage, {where}, {torch.get_num_threads()} threads, "
          f"CrossTask sizes, preset batch sizes)")  # fmt: skip
    print(f"{'preset':<8} {'s/step':>9} {'vs pdpp':>8} {'data share':>11}")
    for name, (seconds, share) in rows.items():
        flag = "" if share < 0.05 else "  (over 5 %)"
        print(f"{name:<8} {seconds:>9.3f} {seconds / base:>7.2f}x {100 * share:>10.2f}%{flag}")
    worst = max(share for _, share in rows.values())
    print(f"worst data share {100 * worst:.2f} % (target < 5 %)")
    np.testing.assert_array_less(worst, 0.05)


if __name__ == "__main__":
    main()
