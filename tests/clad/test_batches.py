"""The batch planner: a step's batch is a pure function of (seed, stage, step) and the rank."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from builders.toy import DATASET

from clad.config import RunConfig, build_config
from clad.data.batches import StepBatches, in_order, stage_stream
from clad.data.windows import WindowStore
from clad.training.ddp import DistContext
from pipeline.stages.materialise import materialise_windows


class RowsOnly:
    """A stand-in store whose batch is the rows asked for (the plan alone, nothing read)."""

    def get(self, rows: np.ndarray) -> RowsOnly:
        self.rows = np.asarray(rows)
        return self

    def to(self, device: torch.device) -> np.ndarray:
        return self.rows


def _config(batch_size: int = 8, seed: int = 0) -> RunConfig:
    base = {"data": {"store": "s.zarr", "dataset": DATASET}, "out_dir": "run"}
    overrides = (f"train.batch_size={batch_size}", f"train.seed={seed}")
    return build_config("tiny", overrides=overrides, base=base)


def _ctx(rank: int = 0, world_size: int = 1) -> DistContext:
    return DistContext(rank, world_size, rank, torch.device("cpu"))


def test_pinned_batches_have_not_moved():
    """The rows clad-train has always drawn for seed 0 (a change here changes every run)."""
    batches = StepBatches(RowsOnly(), np.arange(100), _config(), _ctx())  # type: ignore[arg-type]
    assert batches("vae", 0).tolist() == [82, 36, 20, 5, 93, 16, 94, 52]
    assert batches("classifier", 0).tolist() == [65, 45, 69, 50, 18, 86, 80, 9]
    assert batches("diffusion", 0).tolist() == [75, 88, 27, 62, 65, 17, 56, 96]
    assert batches("diffusion", 13).tolist() == [88, 26, 37, 31, 74, 45, 62, 71]  # epoch 1


def test_a_step_depends_only_on_seed_stage_step_and_rank():
    indices = np.arange(3, 603, 2)
    fresh = StepBatches(RowsOnly(), indices, _config(seed=4), _ctx())  # type: ignore[arg-type]
    steps = [(s, k) for s in ("vae", "diffusion") for k in (0, 1, 36, 37, 200)]
    expected = [fresh(s, k).tolist() for s, k in steps]
    resumed = StepBatches(RowsOnly(), indices, _config(seed=4), _ctx())  # type: ignore[arg-type]
    assert [resumed(s, k).tolist() for s, k in reversed(steps)] == expected[::-1]
    other = StepBatches(RowsOnly(), indices, _config(seed=5), _ctx())  # type: ignore[arg-type]
    assert other("vae", 0).tolist() != expected[0]
    epoch = np.concatenate([fresh("vae", k) for k in range(fresh.per_epoch)])
    assert len(np.unique(epoch)) == len(epoch) == fresh.per_epoch * 8  # no window twice


def test_ranks_split_the_global_batch():
    indices = np.arange(500)
    whole = StepBatches(RowsOnly(), indices, _config(), _ctx())  # type: ignore[arg-type]
    for step in (0, 9, 70):
        shares = [
            StepBatches(RowsOnly(), indices, _config(), _ctx(r, 3))(  # type: ignore[arg-type]
                "classifier", step
            )
            for r in range(3)
        ]
        assert sorted(np.concatenate(shares).tolist()) == sorted(whole("classifier", step).tolist())


def test_streams_of_the_first_stages_are_fixed_and_new_stages_get_their_own():
    assert [stage_stream(s) for s in ("vae", "classifier", "diffusion")] == [0, 1, 2]
    assert stage_stream("prior") == stage_stream("prior") > 2
    assert stage_stream("prior") != stage_stream("graph")


def test_in_order_cuts_consecutive_batches():
    cut = in_order(np.arange(10, 20), 4)
    assert [c.tolist() for c in cut] == [[10, 11, 12, 13], [14, 15, 16, 17], [18, 19]]
    assert in_order(np.zeros(0, np.int64), 4) == []


@pytest.fixture(scope="module")
def stores(tmp_path_factory, make_toy_store):
    """The same 900 windows (4 chunks of 256) in memory and streamed."""
    tmp = tmp_path_factory.mktemp("batches")
    toy = make_toy_store(tmp / "s.zarr", tmp, per_video=150)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    url = toy.store.url
    memory = WindowStore.open(url, DATASET, "kepp", 3)
    streamed = WindowStore.open(url, DATASET, "kepp", 3, memory_limit_bytes=0)
    return memory, streamed


def test_validation_batches_are_bitwise_the_same_in_memory_and_streamed(stores, monkeypatch):
    memory, streamed = stores
    val = np.sort(np.concatenate([memory.split("val"), memory.split("train")[::3]]))
    reads = []
    real = WindowStore._read_chunk
    monkeypatch.setattr(WindowStore, "_read_chunk", lambda ws, c: reads.append(c) or real(ws, c))
    config = _config(batch_size=100)
    passes = [list(StepBatches(ws, val, config, _ctx()).in_order(val)) for ws in stores]
    assert sorted(reads) == sorted(set(reads)) == sorted(set((val // 256).tolist()))  # once each
    assert [len(b) for b in passes[0]] == [100] * (len(val) // 100) + [len(val) % 100]
    for a, b in zip(*passes, strict=True):
        for name in ("obs", "text", "actions", "task", "index"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.numpy().tobytes() == y.numpy().tobytes()
    np.testing.assert_array_equal(np.concatenate([b.index for b in passes[1]]), val)


def test_streamed_read_of_shuffled_batches_reads_the_right_rows(stores):
    memory, streamed = stores
    rows = [np.array([899, 0, 3, 3]), np.array([512, 255, 256]), np.array([7])]
    for a, b in zip(memory.read(rows), streamed.read(rows), strict=True):
        assert torch.equal(a.obs, b.obs) and torch.equal(a.text, b.text)
        assert a.index.tolist() == b.index.tolist()
