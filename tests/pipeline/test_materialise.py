"""Materialised windows: obs / text gathered right, train-only min-max, stage bookkeeping."""

from __future__ import annotations

import uuid

import numpy as np
import pyarrow as pa
import pytest
from builders.toy import DATASET

from pipeline.stages.materialise import materialise_stage, materialise_windows
from schemas import SPLITS, StoreError, layout


@pytest.fixture(params=["disk", "memory"])
def root(request, tmp_path):
    if request.param == "disk":
        return tmp_path / "s.zarr"
    return f"memory://{uuid.uuid4().hex}/s.zarr"


def _arrays(store, horizon=3):
    group = store.group(DATASET, mode="r")[layout.window_group("kepp", horizon)]
    return {name: group[name][:] for name in group.array_keys()}, dict(group.attrs)


def test_window_arrays_match_the_table_row_by_row(root, tmp_path, make_toy_store, expected_obs):
    toy = make_toy_store(root, tmp_path)
    result = materialise_windows(toy.store, DATASET, "kepp", 3)
    arrays, attrs = _arrays(toy.store)
    n = toy.windows.num_rows
    assert (result.n_windows, result.obs_dim, result.text_encoder) == (n, 24, "import")
    np.testing.assert_array_equal(arrays["obs"], expected_obs(toy))
    actions = np.array(toy.windows.column("actions").to_pylist())
    np.testing.assert_array_equal(arrays["actions"], actions)
    np.testing.assert_array_equal(arrays["text"][:, 0], toy.emb[actions[:, 0]])
    np.testing.assert_array_equal(arrays["text"][:, 1], toy.emb[actions[:, -1]])
    np.testing.assert_array_equal(arrays["task"], toy.windows.column("task_index").to_numpy())
    splits = [SPLITS[s] for s in arrays["split"]]
    assert splits == toy.windows.column("split").to_pylist()
    assert arrays["obs"].dtype == np.float32 and arrays["actions"].dtype == np.int32
    assert attrs["digest"] == toy.store.stage_digest(DATASET, materialise_stage("kepp", 3))
    group = toy.store.group(DATASET, mode="r")[layout.window_group("kepp", 3)]
    assert group["obs"].chunks[0] == 256


def test_min_max_is_fitted_on_train_windows_only(tmp_path, make_toy_store):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    arrays, _ = _arrays(toy.store)
    train = arrays["split"] == SPLITS.index("train")
    np.testing.assert_array_equal(arrays["obs_min"], arrays["obs"][train].min(axis=(0, 1)))
    np.testing.assert_array_equal(arrays["obs_max"], arrays["obs"][train].max(axis=(0, 1)))
    np.testing.assert_array_equal(arrays["text_max"], arrays["text"][train].max(axis=(0, 1)))
    assert arrays["obs_min"].shape == (24,) and arrays["text_min"].shape == (6,)
    # the test split reaches outside the train range somewhere, so the fit really excluded it
    assert (arrays["obs"][~train] > arrays["obs_max"]).any()


def test_up_to_date_stage_is_skipped_and_upstream_change_redoes_it(
    tmp_path, make_toy_store, write_text
):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path)
    first = materialise_windows(toy.store, DATASET, "kepp", 3)
    again = materialise_windows(toy.store, DATASET, "kepp", 3)
    assert not first.skipped and again.skipped and again.n_windows == first.n_windows
    emb = write_text(toy.store, tmp_path, seed=7)  # new embeddings: text stage digest changes
    redone = materialise_windows(toy.store, DATASET, "kepp", 3)
    arrays, _ = _arrays(toy.store)
    assert not redone.skipped
    np.testing.assert_array_equal(arrays["text"][:, 0], emb[arrays["actions"][:, 0]])


def test_without_text_stage_writes_the_rest_and_says_so(tmp_path, make_toy_store):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path, text=False)
    result = materialise_windows(toy.store, DATASET, "kepp", 3)
    arrays, attrs = _arrays(toy.store)
    assert result.text_encoder is None and "without text" in result.notes[0]
    assert "text" not in arrays and "obs" in arrays and attrs["text_dim"] is None


def test_several_encoders_need_a_name(tmp_path, make_toy_store, write_text):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path)
    other = write_text(toy.store, tmp_path, name="other", seed=3)
    with pytest.raises(StoreError, match="several text encoders.*import, other"):
        materialise_windows(toy.store, DATASET, "kepp", 3)
    with pytest.raises(StoreError, match=r"no text:minilm stage \(present: import, other\)"):
        materialise_windows(toy.store, DATASET, "kepp", 3, text_encoder="minilm")
    materialise_windows(toy.store, DATASET, "kepp", 3, text_encoder="other")
    arrays, _ = _arrays(toy.store)
    np.testing.assert_array_equal(arrays["text"][:, 1], other[arrays["actions"][:, -1]])


def test_missing_upstream_stage_names_the_command(tmp_path, make_toy_store):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path)
    with pytest.raises(StoreError, match=r"\[windows:kepp_T4\].*clad-data windows"):
        materialise_windows(toy.store, DATASET, "kepp", 4)
    toy.store.uncommit(DATASET, "features")
    with pytest.raises(StoreError, match=r"\[features\].*features import"):
        materialise_windows(toy.store, DATASET, "kepp", 3)


def test_frame_outside_the_video_is_refused_and_nothing_committed(tmp_path, make_toy_store):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path)
    frames = toy.windows.column("obs_goal_frames").to_pylist()
    frames[0] = [18, 19, 20]  # video v0 has 20 frames
    bad = toy.windows.set_column(
        toy.windows.schema.get_field_index("obs_goal_frames"),
        toy.windows.schema.field("obs_goal_frames"),
        pa.array(frames, pa.list_(pa.int32())),
    )
    toy.store.write_tables(DATASET, {layout.windows_table("kepp", 3): bad})
    with pytest.raises(StoreError, match=r"windows_kepp_T3.parquet \[obs_goal_frames\]"):
        materialise_windows(toy.store, DATASET, "kepp", 3)
    assert toy.store.stage_digest(DATASET, materialise_stage("kepp", 3)) is None
