"""The training reader: in-memory and streamed modes agree; a pickled copy opens its own handles."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from builders.toy import DATASET, N_ACTIONS

from clad.data.windows import WindowStore
from pipeline.stages.materialise import materialise_windows
from pipeline.store import StageRecord
from schemas import SPLITS, StoreError, layout
from schemas.stages import materialise_stage


@pytest.fixture(scope="module")
def materialised(tmp_path_factory, make_toy_store):
    """900 windows (4 chunks of 256, the last partial) in a disk store."""
    tmp = tmp_path_factory.mktemp("data")
    toy = make_toy_store(tmp / "s.zarr", tmp, per_video=150)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    group = toy.store.group(DATASET, mode="r")[layout.window_group("kepp", 3)]
    arrays = {name: group[name][:] for name in ("obs", "text", "actions", "task", "split")}
    return toy, arrays


def _open(toy, streamed: bool) -> WindowStore:
    limit = 0 if streamed else None
    return WindowStore.open(toy.store.url, DATASET, "kepp", 3, memory_limit_bytes=limit)


def _check_rows(batch, arrays) -> None:
    rows = batch.index.numpy()
    np.testing.assert_array_equal(batch.obs.numpy(), arrays["obs"][rows])
    np.testing.assert_array_equal(batch.text.numpy(), arrays["text"][rows])
    np.testing.assert_array_equal(batch.actions.numpy(), arrays["actions"][rows])
    np.testing.assert_array_equal(batch.task.numpy(), arrays["task"][rows])
    assert batch.actions.dtype == torch.int64 and batch.obs.dtype == torch.float32


def test_meta_norm_and_tables(materialised):
    toy, arrays = materialised
    ws = _open(toy, streamed=False)
    meta = ws.meta
    assert ws.in_memory and len(ws) == meta.n_windows == 900
    assert (meta.n_tasks, meta.n_actions, meta.obs_dim, meta.text_dim) == (2, N_ACTIONS, 24, 6)
    assert (meta.horizon, meta.m_frames, meta.text_encoder) == (3, 3, "import")
    assert meta.digest == toy.store.stage_digest(DATASET, materialise_stage("kepp", 3))
    train = ws.split("train")
    np.testing.assert_array_equal(train, np.flatnonzero(arrays["split"] == SPLITS.index("train")))
    np.testing.assert_array_equal(ws.norm.obs_min, arrays["obs"][train].min(axis=(0, 1)))
    assert ws.video_ids()[:2].tolist() == ["v0", "v0"] and len(ws.video_ids()) == 900
    assert ws.action_descriptions()[1] == "step 1" and ws.task_names() == ["A", "B"]
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        ws.split("dev")


@pytest.mark.parametrize("streamed", [False, True])
def test_get_reads_any_order_with_repeats(materialised, streamed):
    toy, arrays = materialised
    ws = _open(toy, streamed)
    assert ws.in_memory is not streamed
    batch = ws.get(np.array([899, 3, 3, 512, 0]))
    assert len(batch) == 5 and batch.index.tolist() == [899, 3, 3, 512, 0]
    _check_rows(batch, arrays)
    with pytest.raises(IndexError):
        ws.get(np.array([900]))


def test_pickled_store_opens_its_own_handles(materialised):
    toy, arrays = materialised
    ws = _open(toy, True)
    ws.get(np.array([1]))  # opens handles in this process
    copy = pickle.loads(pickle.dumps(ws))
    assert copy._arrays == {}
    _check_rows(copy.get(np.array([7, 300])), arrays)


def test_missing_windows_say_what_to_run(tmp_path, make_toy_store):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path, per_video=5)
    with pytest.raises(
        StoreError, match="run clad-data windows --dataset toy --setting kepp --T 3"
    ):
        WindowStore.open(toy.store.url, DATASET, "kepp", 3)


def test_a_missing_store_or_dataset_is_named(tmp_path, make_toy_store):
    with pytest.raises(StoreError, match="no store here"):
        WindowStore.open(str(tmp_path / "absent.zarr"), DATASET, "kepp", 3)
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path, per_video=5)
    with pytest.raises(StoreError, match="dataset 'other' is not in this store"):
        WindowStore.open(toy.store.url, "other", "kepp", 3)


def test_no_text_gives_empty_text_and_memory_store_works(tmp_path, make_toy_store):
    toy = make_toy_store("memory://data-no-text/s.zarr", tmp_path, per_video=5, text=False)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    ws = WindowStore.open(toy.store.url, DATASET, "kepp", 3)
    batch = ws.get(np.arange(4))
    assert batch.text.shape == (4, 2, 0) and batch.obs.shape == (4, 2, 24)
    assert ws.meta.text_encoder is None and ws.norm.text_min.shape == (0,)


def test_arrays_not_matching_the_manifest_are_refused(tmp_path, make_toy_store):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path, per_video=5)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    toy.store.commit(DATASET, StageRecord(materialise_stage("kepp", 3), {}, {"other": 1}))
    with pytest.raises(StoreError, match="do not match the manifest"):
        WindowStore.open(toy.store.url, DATASET, "kepp", 3)
