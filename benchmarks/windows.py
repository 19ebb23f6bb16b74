"""How fast the window rules run on a COIN-size dataset, against a per-video loop.

Usage: python benchmarks/windows.py [--videos 10070] [--repeat 3]

The dataset is synthetic but COIN-shaped (10,070 videos, about 3.9 steps each, lengths in
seconds with some videos too short, so drops and clamps happen). The baseline is the per-video
Python loop the peer loaders run, measured in the same process; the vectorised rows are
``pipeline.curation.make_windows`` and the whole stage (``build_windows``: tables read, rules,
Parquet written, manifest committed). Medians of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.curation import make_windows
from pipeline.stages.windows import WindowsConfig, build_windows
from pipeline.store import StageRecord, Store
from schemas.tables import DROP_RULE_KEY, STEPS, VIDEOS

HORIZONS = (3, 4, 5, 6)


def synthetic(n_videos: int, seed: int = 0) -> dict[str, np.ndarray]:
    """COIN-shaped steps: k ~ 1 + Poisson(2.9), 1-20 s segments with gaps, n near the last end."""
    rng = np.random.default_rng(seed)
    k = 1 + rng.poisson(2.9, n_videos)
    length = rng.uniform(1, 20, k.sum())
    gap = rng.uniform(0, 10, k.sum())
    offsets = np.concatenate([[0], np.cumsum(k)])
    video = np.repeat(np.arange(n_videos), k)
    # segments follow each other with gaps; each video's clock starts at 0
    clock = np.cumsum(length + gap)
    video_start = (clock - length - gap)[offsets[:-1]]
    end = clock - video_start[video]
    start = end - length
    last_end = end[offsets[1:] - 1]
    n_frames = np.ceil(last_end + rng.normal(5, 4, n_videos)).clip(0).astype(np.int64)
    action = rng.integers(0, 778, k.sum())
    return dict(offsets=offsets, video=video, start=start, end=end, action=action, n=n_frames)


def loop_windows(data: dict[str, np.ndarray], horizon: int) -> int:
    """The baseline: one video at a time, in Python, the way peer dataloaders build kepp windows."""
    windows = []
    offsets = data["offsets"]
    for v in range(len(offsets) - 1):
        n = int(data["n"][v])
        rows = range(offsets[v], offsets[v + 1])
        steps = [
            (math.floor(data["start"][r]), math.ceil(data["end"][r]), int(data["action"][r]))
            for r in rows
        ]
        if n < 3 or steps[-1][1] > n:
            continue
        steps = [(min(s, n - 1), min(e, n - 1), a) for s, e, a in steps]
        steps = [steps[0]] * max(horizon - len(steps), 0) + steps
        for i in range(len(steps) - horizon + 1):
            window = steps[i : i + horizon]
            s, e = window[0][0], max(2, window[-1][1])
            o_s = [n - 3, n - 2, n - 1] if s + 3 > n else [max(s - 1, 0) + j for j in range(3)]
            o_g = [e - 2, e - 1, e] if e >= n - 1 else [e - 1, e, e + 1]
            windows.append(([a for _, _, a in window], o_s, o_g))
    return len(windows)


def vectorised(data: dict[str, np.ndarray], setting: str, horizon: int) -> int:
    args = (data["offsets"], data["start"], data["end"], data["action"], data["n"])
    return len(make_windows(*args, "last_end_beyond", setting, horizon).video)


def stage(data: dict[str, np.ndarray], root: Path, frames: Path, horizon: int) -> int:
    config = WindowsConfig("bench", "kepp", horizon, frames=frames, force=True)
    return build_windows(Store(root), config).n_windows


def write_store(data: dict[str, np.ndarray], root: Path) -> Path:
    """An ingested store holding the synthetic videos and steps, and a --frames file."""
    n_videos = len(data["n"])
    ids = [f"v{i:05d}" for i in range(n_videos)]
    videos = {
        "video_id": ids,
        "task_index": np.zeros(n_videos, np.int32),
        "split": ["train"] * n_videos,
        "n_frames": pa.nulls(n_videos, pa.int32()),
        "fps": np.ones(n_videos, np.float32),
        "duration_s": pa.nulls(n_videos, pa.float64()),
        "source": ids,
        "feature_stem": ids,
    }
    order = np.arange(len(data["video"])) - data["offsets"][data["video"]]
    steps = {
        "video_id": pa.array(ids).take(pa.array(data["video"])),
        "order": order.astype(np.int32),
        "action_index": data["action"].astype(np.int32),
        "start_s": data["start"],
        "end_s": data["end"],
    }
    store = Store(root)
    tables = {"videos": pa.table(videos, schema=VIDEOS), "steps": pa.table(steps, schema=STEPS)}
    store.write_tables("bench", tables, {"videos": {DROP_RULE_KEY: "last_end_beyond"}})
    store.commit("bench", StageRecord("ingest", inputs={}, params={"synthetic": n_videos}))
    frames = root.parent / "frames.json"
    frames.write_text(json.dumps(dict(zip(ids, data["n"].tolist(), strict=True))))
    return frames


def median_time(fn, repeat: int) -> tuple[float, int]:
    times, result = [], 0
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--videos", type=int, default=10070)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    data = synthetic(args.videos)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s.zarr"
        frames = write_store(data, root)
        runs = {
            "per-video loop (baseline)": lambda: sum(loop_windows(data, t) for t in HORIZONS),
            "make_windows (vectorised)": lambda: sum(vectorised(data, "kepp", t) for t in HORIZONS),
            "build_windows (stage, I/O)": lambda: sum(
                stage(data, root, frames, t) for t in HORIZONS
            ),
        }
        timed = {name: median_time(fn, args.repeat) for name, fn in runs.items()}
    base = timed["per-video loop (baseline)"][0]
    print(f"{args.videos} videos, {len(data['start'])} steps, T in {HORIZONS}, kepp")
    print(f"{'method':<28} {'windows':>9} {'seconds':>9} {'windows/s':>12} {'speed-up':>9}")
    for name, (seconds, windows) in timed.items():
        rate = windows / seconds
        print(f"{name:<28} {windows:>9} {seconds:>9.3f} {rate:>12,.0f} {base / seconds:>8.1f}x")


if __name__ == "__main__":
    main()
