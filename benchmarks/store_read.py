"""Import and read speed of the store on a CrossTask-size corpus, against the peers' loader.

Usage: python benchmarks/store_read.py [--videos 2750] [--seconds 300] [--workers 2]

Simulated S3D-format files (pickled dicts with ``frames_features`` [n, 512] float32, n about
``--seconds``, in the released archives' byte format; 2750 x 300 s is about 1.7 GB) and CrossTask-like tables (18 tasks, 105 actions,
4-12 steps per video). One run measures:

- ``features import`` (skim, then read, hash, check and write each file once) with ``--workers``
  threads (the CLI's default) and processes against a raw copy of the same files (each file's
  bytes read and appended to one file, one process): the floor no import can beat, since every
  byte must be read and written once, here with no parsing, no checks, no hashing and no shard
  layout. ``--repeat`` rounds alternate the three (median each; the ratio is of the medians),
  then the windows and materialise stages (pdpp, T=3);
- random batches of 256 windows (o_s, o_g: 2 x 3 x 512 floats each) from
  the PDPP-style loader (``np.load`` of one pickled per-video file per window, then slice),
  the raw concatenated ``features`` array in the store (one ``oindex`` read per batch),
  ``clad.data.windows.WindowStore`` in memory and streamed (memory limit below the tensor's size),
  and a plain numpy gather from the same window bytes already in memory;
- full epochs as ``clad.data.batches`` plans them (in memory and streamed): a shuffled training epoch
  (``WindowStore.get`` per batch of a permutation), a chunk-shuffled one (``train.shuffle_buffer``
  = ``--shuffle-buffer``: ``clad.data.shuffle.ChunkStream``, whole chunks read in a shuffled order
  on a background thread) and a validation pass in store order (``WindowStore.read``, each chunk
  read whole once), the baseline of the chunk-shuffled epoch (target >= 0.5x).

Page cache is warm for every path (each reads the same bytes once before timing). Medians of
``--repeat`` timings; ratios are against the PDPP-style loader and the in-memory gather.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.distributed import SchedulerConfig
from pipeline.files.released import write_feature_file
from pipeline.stages.features_import import ImportConfig, import_features
from pipeline.stages.materialise import materialise_windows
from pipeline.stages.windows import WindowsConfig, build_windows
from pipeline.store import StageRecord, Store
from schemas import layout
from schemas.tables import ACTIONS, DROP_RULE_KEY, STEPS, TASKS, VIDEOS

DATASET = "crosstask_sim"
BATCH = 256


@dataclass(frozen=True)
class BenchConfig:
    """What the benchmark builds and how long it measures."""

    videos: int = 2750  # CrossTask size
    seconds: int = 300  # mean video length (frames at 1 per second)
    dim: int = 512  # S3D feature dim
    workers: int = 2  # import workers (processes)
    chunk_frames: int = 128  # features inner chunk rows (ImportConfig default)
    repeat: int = 3  # timings per path (median reported)
    pdpp_batches: int = 8  # batches timed for the slow per-file loader
    batches: int = 50  # batches timed for the other paths
    seed: int = 0
    torch_threads: int = 0  # intra-op threads (0: torch's default; the reader must not care)
    reads: int = 1  # 0: the import rows only (no windows, no read paths)
    shuffle_buffer: int = 2048  # windows of the chunk-shuffled epoch's buffer


# -- the corpus ----------------------------------------------------------------------------
def write_corpus(config: BenchConfig, source: Path, store: Store) -> list[Path]:
    """Feature files in ``source`` and the base tables in ``store``; returns the file paths."""
    rng = np.random.default_rng(config.seed)
    lengths = rng.integers(config.seconds * 4 // 5, config.seconds * 6 // 5 + 1, config.videos)
    source.mkdir(parents=True)
    paths = []
    for row, n in enumerate(lengths):
        frames = rng.random((int(n), config.dim), dtype=np.float32)
        # the byte format of the released S3D archives: a pickled dict under a .npy name
        paths.append(write_feature_file(source / f"task{row % 18}_vid{row:05d}.npy", frames))
    _write_tables(store, lengths, rng)
    return paths


def _write_tables(store: Store, lengths: np.ndarray, rng: np.random.Generator) -> None:
    ids = [f"vid{row:05d}" for row in range(len(lengths))]
    tasks = pa.table(
        {
            "task_index": range(18),
            "task_key": [f"t{t}" for t in range(18)],
            "name": [f"task {t}" for t in range(18)],
        },
        schema=TASKS,
    )
    actions = pa.table(
        {
            "action_index": range(105),
            "description": [f"a{a}" for a in range(105)],
            "task_index": [[a % 18] for a in range(105)],
            "keys": [[f"t{a % 18}_{a}"] for a in range(105)],
        },
        schema=ACTIONS,
    )
    videos = pa.table(
        {
            "video_id": ids,
            "task_index": [r % 18 for r in range(len(ids))],
            "split": ["train" if rng.random() < 0.7 else "test" for _ in ids],
            "n_frames": pa.nulls(len(ids), pa.int32()),
            "fps": [1.0] * len(ids),
            "duration_s": lengths.astype(float),
            "source": [f"{v}.csv" for v in ids],
            "feature_stem": [f"task{r % 18}_{v}" for r, v in enumerate(ids)],
        },
        schema=VIDEOS,
    )
    rows = []
    for vid, n in zip(ids, lengths, strict=True):
        k = int(rng.integers(4, 13))
        starts = np.sort(rng.uniform(0, n - 20, k))
        for order, start in enumerate(starts):
            end = min(start + rng.uniform(2, 15), n - 1)
            rows.append(
                {
                    "video_id": vid,
                    "order": order,
                    "action_index": int(rng.integers(105)),
                    "start_s": float(start),
                    "end_s": float(end),
                }
            )
    steps = pa.Table.from_pylist(rows, schema=STEPS)
    tables = {"tasks": tasks, "actions": actions, "videos": videos, "steps": steps}
    store.write_tables(
        DATASET, tables, extra_metadata={"videos": {DROP_RULE_KEY: "any_start_beyond"}}
    )
    store.commit(
        DATASET, StageRecord("ingest", inputs={"simulated": "seed"}, params={"n": len(ids)})
    )


# -- read paths ----------------------------------------------------------------------------
@dataclass(frozen=True)
class WindowFrames:
    """Where each window's 2 x M observation frames are, per file and in the store."""

    files: list[Path]  # per window: its video's feature file
    local: np.ndarray  # int64 [W, 2*M]: frames within the video (start frames, goal frames)
    rows: np.ndarray  # int64 [W, 2*M]: rows of the concatenated ``features`` array


def window_frames(store: Store, paths: list[Path]) -> WindowFrames:
    table = store.read_table(DATASET, layout.windows_table("pdpp", 3))
    videos = store.read_table(DATASET, "videos").column("video_id").to_pylist()
    row_of = {v: i for i, v in enumerate(videos)}
    video_rows = np.array([row_of[v] for v in table.column("video_id").to_pylist()])
    local = np.concatenate(
        [np.array(table.column(c).to_pylist()) for c in ("obs_start_frames", "obs_goal_frames")],
        axis=1,
    ).astype(np.int64)
    offsets = store.group(DATASET, mode="r")[layout.OFFSETS][:]
    return WindowFrames([paths[r] for r in video_rows], local, offsets[video_rows][:, None] + local)


def pdpp_batch(frames: WindowFrames, idx: np.ndarray) -> np.ndarray:
    """The peers' loader: load the video's pickled file per window, slice, concatenate."""
    out = []
    for w in idx:  # trusted, self-written files: the unrestricted load IS the baseline
        video = np.load(frames.files[w], allow_pickle=True)["frames_features"]  # PDPP's own line
        out.append(video[frames.local[w]].reshape(2, -1))
    return np.stack(out)


def raw_store_batch(features, frames: WindowFrames, idx: np.ndarray) -> np.ndarray:
    """One read of the concatenated features for the batch's frames, then a local gather."""
    rows = frames.rows[idx].reshape(-1)
    unique, inverse = np.unique(rows, return_inverse=True)
    return features.oindex[unique, :][inverse].reshape(len(idx), 2, -1)


def rate(fn: Callable[[np.ndarray], object], batches: list[np.ndarray], repeat: int) -> float:
    """Windows per second: the median over ``repeat`` passes of ``fn`` over ``batches``."""
    fn(batches[0])  # warm caches and handles
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        for idx in batches:
            fn(idx)
        times.append(time.perf_counter() - start)
    return sum(len(b) for b in batches) / statistics.median(times)


def epoch_rate(ws, indices: np.ndarray, repeat: int, shuffle: str, buffer: int = 0) -> float:
    """Windows/s of a whole epoch: ``shuffle`` "permutation", "chunks" (``buffer``) or "none"."""
    from clad.data.batches import in_order
    from clad.data.shuffle import ChunkStream, chunk_order

    def one_epoch(seed: int) -> int:
        rng = np.random.default_rng(seed)
        if shuffle == "none":
            return sum(len(b) for b in ws.read(in_order(indices, BATCH)))
        if shuffle == "chunks":
            order = chunk_order(indices, ws.chunk, buffer, rng)
            return sum(len(b) for b in ChunkStream(ws, order, BATCH, len(indices) // BATCH))
        order = rng.permutation(indices)
        return sum(len(ws.get(rows)) for rows in in_order(order, BATCH))

    one_epoch(0)
    times = []
    for seed in range(repeat):
        start = time.perf_counter()
        n = one_epoch(seed + 1)
        times.append(time.perf_counter() - start)
    return n / statistics.median(times)


# -- the import ----------------------------------------------------------------------------
def raw_copy(paths: list[Path], out: Path) -> tuple[float, float]:
    """Seconds and CPU seconds to read every feature file and append its bytes to ``out``."""
    start, cpu = time.perf_counter(), _cpu()
    with open(out, "wb") as f:
        for path in paths:
            f.write(path.read_bytes())
    elapsed = time.perf_counter() - start, _cpu() - cpu
    out.unlink()
    return elapsed


def _cpu() -> float:
    """User + system seconds of this process and its finished children (the import's workers)."""
    own, children = (
        resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


SCHEDULERS = ("threads", "processes")  # the CLI's default, and spawned worker processes


@dataclass(frozen=True)
class ImportTimes:
    raw: list[tuple[float, float]]  # (seconds, CPU seconds) per raw copy
    imports: dict[str, list[tuple[float, float]]]  # the same per ``features import``, by scheduler
    frames: int


def time_imports(config: BenchConfig, work: Path, base: Store, paths: list[Path]):
    """Alternate a raw copy and an import per scheduler (each into a copy of ``base``); the last
    store stays.

    Each timed path starts right after the previous one's 1.7 GB was deleted, and an untimed raw
    copy goes first: on this project's VMs, writing 1.7 GB took 0.4 s of kernel time right
    after 1.7 GB was deleted and 3.9-4.4 s on memory the guest had not touched for seconds (or
    ever), so whichever path ran first would otherwise pay that alone. CPU seconds (this
    process and its workers) are printed beside the wall time: on 2 cores shared with other
    jobs they vary less.
    """
    source = work / "processed_data"
    raw_copy(paths, work / "raw.bin")
    raw: list[tuple[float, float]] = []
    imports: dict[str, list[tuple[float, float]]] = {kind: [] for kind in SCHEDULERS}
    store = None
    for round_ in range(config.repeat):
        raw.append(raw_copy(paths, work / "raw.bin"))
        for kind in SCHEDULERS:
            if store is not None:
                shutil.rmtree(store.root)
            store = Store(work / f"store_{round_}_{kind}.zarr")
            shutil.copytree(base.root, store.root)
            sched = SchedulerConfig(kind, workers=config.workers)
            t0, cpu = time.perf_counter(), _cpu()
            imported = import_features(
                store,
                ImportConfig(DATASET, source, chunk_frames=config.chunk_frames, scheduler=sched),
            )
            imports[kind].append((time.perf_counter() - t0, _cpu() - cpu))
    assert store is not None  # repeat >= 1
    return store, ImportTimes(raw, imports, imported.total_frames)


def _print_imports(config: BenchConfig, times: ImportTimes, size_gb: float) -> None:
    raw = statistics.median(t for t, _ in times.raw)
    raw_cpu = statistics.median(c for _, c in times.raw)
    print(
        f"\n{times.frames} frames, {size_gb:.2f} GB; medians of {config.repeat}, alternated; "
        f"load {os.getloadavg()[0]:.1f}"
    )
    head = f"{'s':>6s} {'GB/s':>5s} {'x raw':>5s} {'CPU s':>6s} {'x raw':>5s}"
    print(f"{'import path':40s} {head}  runs (s)")
    rows = [("raw copy: read files, write one file", times.raw)]
    rows += [(f"features import, {config.workers} {k}", times.imports[k]) for k in SCHEDULERS]
    for name, runs in rows:
        value, cpu = statistics.median(t for t, _ in runs), statistics.median(c for _, c in runs)
        every = " ".join(f"{t:.2f}" for t, _ in runs)
        print(
            f"{name:40s} {value:6.2f} {size_gb / value:5.2f} {value / raw:5.2f} {cpu:6.2f} "
            f"{cpu / raw_cpu:5.2f}  {every}"
        )
    for kind in SCHEDULERS:
        imported = statistics.median(t for t, _ in times.imports[kind])
        ok = imported <= 3 * raw
        print(
            f"{'PASS' if ok else 'FAIL'}  import ({kind}) within 3x of the raw copy: "
            f"{imported / raw:.2f}x"
        )


# -- the run -------------------------------------------------------------------------------
def run(config: BenchConfig, work: Path) -> None:
    import torch

    from clad.data.windows import WindowStore

    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    store = Store(work / "store.zarr")
    t0 = time.perf_counter()
    paths = write_corpus(config, work / "processed_data", store)
    size_gb = sum(p.stat().st_size for p in paths) / 1e9
    print(
        f"corpus: {config.videos} files, {size_gb:.2f} GB, written in {time.perf_counter() - t0:.1f} s"
    )
    store, imports = time_imports(config, work, store, paths)
    _print_imports(config, imports, size_gb)
    if not config.reads:
        return
    import_s = statistics.median(t for t, _ in imports.imports["threads"])
    t0 = time.perf_counter()
    build_windows(store, WindowsConfig(DATASET, "pdpp", 3))
    materialise_windows(store, DATASET, "pdpp", 3)
    windows_s = time.perf_counter() - t0
    print(f"windows + materialise: {windows_s:.1f} s")

    frames = window_frames(store, paths)
    n = len(frames.files)
    rng = np.random.default_rng(config.seed)
    batches = [rng.integers(0, n, BATCH) for _ in range(config.batches)]
    memory = WindowStore.open(store.root, DATASET, "pdpp", 3)
    limit = memory._memory["obs"].nbytes // 4  # a quarter of the obs tensor: streamed
    streamed = WindowStore.open(store.root, DATASET, "pdpp", 3, memory_limit_bytes=limit)
    assert memory.in_memory and not streamed.in_memory
    in_memory_obs = memory._memory["obs"].copy()  # the same bytes, as a plain array
    features = store.group(DATASET, mode="r")[layout.FEATURES]
    check = batches[0][:8]
    assert np.array_equal(pdpp_batch(frames, check), raw_store_batch(features, frames, check))
    assert np.array_equal(pdpp_batch(frames, check), memory.get(check).obs.numpy())

    rows = [
        (
            "PDPP-style: np.load per window",
            rate(lambda i: pdpp_batch(frames, i), batches[: config.pdpp_batches], config.repeat),
        ),
        (
            "store: raw features, 1 read/batch",
            rate(lambda i: raw_store_batch(features, frames, i), batches, config.repeat),
        ),
        ("store: WindowStore.get, in memory", rate(memory.get, batches, config.repeat)),
        ("store: WindowStore.get, streamed", rate(streamed.get, batches, config.repeat)),
        (
            "in-memory numpy gather (same bytes)",
            rate(lambda i: in_memory_obs[i], batches, config.repeat),
        ),
    ]
    every = np.arange(n)
    epochs = [
        ("epoch: shuffled, in memory", epoch_rate(memory, every, config.repeat, "permutation")),
        ("epoch: shuffled, streamed", epoch_rate(streamed, every, config.repeat, "permutation")),
        ("epoch: in order, in memory", epoch_rate(memory, every, config.repeat, "none")),
    ]
    # the chunk-shuffled stream against the in-order one, alternated, medians of each
    buffer = config.shuffle_buffer
    streams: dict[str, list[float]] = {"none": [], "chunks": []}
    for _ in range(config.repeat):
        for kind, values in streams.items():
            values.append(epoch_rate(streamed, every, 1, kind, buffer))
    in_order_rate, chunked = (statistics.median(v) for v in streams.values())
    epochs += [
        ("epoch: in order, streamed", in_order_rate),
        (f"epoch: chunk-shuffled (buffer {buffer}), streamed", chunked),
    ]
    _print(config, rows, epochs, import_s, n, limit)


def _print(config, rows, epochs, import_s: float, n_windows: int, limit: int) -> None:
    pdpp, gather = rows[0][1], rows[4][1]
    print(
        f"\n{n_windows} windows (pdpp, T=3), batch {BATCH}; streamed memory limit "
        f"{limit / 1e6:.0f} MB; torch threads {_threads()}; load {os.getloadavg()[0]:.1f}"
    )
    print(f"{'read path':46s} {'windows/s':>12s} {'x PDPP':>8s} {'/ gather':>9s}")
    for name, value in rows + epochs:
        print(f"{name:46s} {value:12,.0f} {value / pdpp:8.1f} {value / gather:9.2f}")
    store_random = rows[2][1]
    targets = [
        (f"import < 60 s on {config.workers} cores", import_s < 60, f"{import_s:.1f} s"),
        ("random batches >= 40x PDPP", store_random >= 40 * pdpp, f"{store_random / pdpp:.0f}x"),
        (
            "within 2x of in-memory gather",
            store_random * 2 >= gather,
            f"{store_random / gather:.2f}x the gather",
        ),
        ("streamed pass >= 10,000 windows/s", epochs[3][1] >= 10_000, f"{epochs[3][1]:,.0f}/s"),
        (
            "chunk-shuffled >= 0.5x in-order stream",
            epochs[4][1] >= 0.5 * epochs[3][1],
            f"{epochs[4][1] / epochs[3][1]:.2f}x the in-order stream",
        ),
    ]
    print()
    for name, ok, value in targets:
        print(f"{'PASS' if ok else 'FAIL'}  {name:38s} {value}")


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    defaults = BenchConfig()
    for name in (f.name for f in fields(BenchConfig)):
        parser.add_argument(
            f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name)
        )
    parser.add_argument(
        "--workdir", type=Path, default=None, help="Where to build (default: a temp dir)."
    )
    args = vars(parser.parse_args())
    workdir = args.pop("workdir")
    config = BenchConfig(**args)
    work = Path(tempfile.mkdtemp(prefix="store_read_", dir=workdir))
    try:
        run(config, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
