"""The chunk-level shuffle: the randomness ``clad.data.shuffle`` states, and streamed batches that
are bitwise the in-memory ones, resumed mid-epoch or not."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from builders.toy import DATASET

from clad.config import RunConfig, build_config
from clad.data.batches import StepBatches
from clad.data.shuffle import ChunkStream, chunk_order
from clad.data.windows import WindowStore
from clad.training.ddp import DistContext
from pipeline.stages.materialise import materialise_windows

CHUNK = 256


def _order(seed: int, buffer: int, indices: np.ndarray | None = None):
    rows = np.arange(5000) if indices is None else indices
    return chunk_order(rows, CHUNK, buffer, np.random.default_rng(seed))


@pytest.mark.parametrize("buffer", [1, 7, 300, 4096])
def test_every_window_once_and_within_the_buffer_of_its_read_position(buffer):
    indices = np.arange(3, 9000, 3)  # a split: a third of the rows of every chunk
    order = _order(1, buffer, indices)
    assert sorted(order.rows.tolist()) == indices.tolist()
    assert sorted(order.position.tolist()) == list(range(len(indices)))
    displacement = np.abs(np.arange(len(indices)) - order.position)
    assert displacement.max() <= buffer - 1
    # the read order is whole chunks, each once, each in store order
    read = np.empty_like(order.rows)
    read[order.position] = order.rows
    assert sorted(order.chunks.tolist()) == sorted(set((indices // CHUNK).tolist()))
    for k, chunk in enumerate(order.chunks):
        part = read[order.starts[k] : order.starts[k + 1]]
        assert (part // CHUNK == chunk).all() and (np.diff(part) > 0).all()


def test_a_buffer_of_one_keeps_the_read_order_and_shuffles_only_the_chunks():
    order = _order(3, 1)
    assert order.position.tolist() == list(range(5000))
    assert order.chunks.tolist() != sorted(order.chunks.tolist())


def test_same_seed_same_order_other_seed_another():
    a, b, c = _order(5, 512), _order(5, 512), _order(6, 512)
    assert np.array_equal(a.rows, b.rows) and np.array_equal(a.chunks, b.chunks)
    assert not np.array_equal(a.rows, c.rows)


def test_neighbours_swap_as_often_as_stated():
    """Two windows d apart in the read order swap with probability (N - d)^2 / (2 N^2)."""
    buffer, d = 64, 16
    swaps = []
    for seed in range(40):
        rank = np.empty(5000, np.int64)
        rank[_order(seed, buffer).position] = np.arange(5000)
        swaps.append(np.mean(rank[d:] < rank[:-d]))
    expected = (buffer - d) ** 2 / (2 * buffer**2)
    assert abs(np.mean(swaps) - expected) < 0.02


@pytest.fixture(scope="module")
def stores(tmp_path_factory, make_toy_store):
    """The same 900 windows (4 chunks of 256) in memory and streamed."""
    tmp = tmp_path_factory.mktemp("shuffle")
    toy = make_toy_store(tmp / "s.zarr", tmp, per_video=150)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    url = toy.store.url
    memory = WindowStore.open(url, DATASET, "kepp", 3)
    streamed = WindowStore.open(url, DATASET, "kepp", 3, memory_limit_bytes=0)
    assert memory.in_memory and not streamed.in_memory and streamed.chunk == CHUNK
    return memory, streamed


def _config(buffer: int, batch_size: int = 40) -> RunConfig:
    base = {"data": {"store": "s.zarr", "dataset": DATASET}, "out_dir": "run"}
    overrides = (f"train.batch_size={batch_size}", f"train.shuffle_buffer={buffer}")
    return build_config("tiny", overrides=overrides, base=base)


def _ctx(rank: int = 0, world_size: int = 1) -> DistContext:
    return DistContext(rank, world_size, rank, torch.device("cpu"))


def _same(a, b) -> bool:
    names = ("obs", "text", "actions", "task", "index")
    return all(getattr(a, n).numpy().tobytes() == getattr(b, n).numpy().tobytes() for n in names)


def test_streamed_batches_are_the_in_memory_ones_and_each_chunk_is_read_once(stores, monkeypatch):
    memory, streamed = stores
    train = memory.split("train")
    reads = []
    real = WindowStore._read_chunk
    monkeypatch.setattr(WindowStore, "_read_chunk", lambda ws, c: reads.append(c) or real(ws, c))
    config = _config(100)
    mem, stream = (StepBatches(ws, train, config, _ctx()) for ws in stores)
    steps = range(2 * mem.per_epoch)  # two epochs: the second has its own order
    for step in steps:
        assert _same(mem("diffusion", step), stream("diffusion", step))
    stream.close()
    assert len(reads) == 2 * len(set((train // CHUNK).tolist()))  # each chunk once per epoch
    first = np.concatenate([mem.rows("diffusion", k) for k in range(mem.per_epoch)])
    assert len(set(first.tolist())) == len(first) == mem.per_epoch * 40


def test_a_resumed_stream_yields_the_remaining_batches_of_the_epoch(stores):
    memory, streamed = stores
    train = memory.split("train")
    whole = StepBatches(streamed, train, _config(50), _ctx())
    expected = [whole("vae", step) for step in range(whole.per_epoch)]
    whole.close()
    for start in (1, whole.per_epoch // 2, whole.per_epoch - 1):
        resumed = StepBatches(streamed, train, _config(50), _ctx())
        assert resumed.state("vae", start)["batch"] == start
        got = [resumed("vae", step) for step in range(start, resumed.per_epoch)]
        resumed.close()
        assert all(_same(a, b) for a, b in zip(got, expected[start:], strict=True))


def test_ranks_split_the_streamed_global_batch(stores):
    memory, streamed = stores
    train = memory.split("train")
    whole = StepBatches(memory, train, _config(30), _ctx())
    shares = [StepBatches(streamed, train, _config(30), _ctx(r, 3)) for r in range(3)]
    for step in (0, 1, 5):
        parts = [s("classifier", step).index for s in shares]
        assert sorted(torch.cat(parts).tolist()) == sorted(whole.rows("classifier", step).tolist())
    for s in shares:
        s.close()


def test_an_unfinished_stream_stops_its_thread(stores):
    memory, streamed = stores
    order = chunk_order(np.arange(900), CHUNK, 100, np.random.default_rng(0))
    stream = ChunkStream(streamed, order, 10, 90)
    next(stream)
    stream.close()
    assert not stream._thread.is_alive()


def test_a_reading_error_reaches_the_training_thread(stores, monkeypatch):
    memory, streamed = stores

    def broken(ws, chunk):
        raise OSError("disk gone")

    monkeypatch.setattr(WindowStore, "_read_chunk", broken)
    order = chunk_order(np.arange(900), CHUNK, 100, np.random.default_rng(0))
    with pytest.raises(OSError, match="disk gone"):
        next(ChunkStream(streamed, order, 10, 90))
