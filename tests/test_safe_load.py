"""The restricted loader: real feature formats load; anything that would run code is refused."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from features_helpers import RunsCode, frames_for, write_s3d

from pipeline.features.safe_load import load_feature_file
from schemas import InputError


def test_pickled_dict_npy_with_steps(tmp_path):
    frames = frames_for(1, 6, 4)
    steps = {
        "num_steps": np.int64(2),
        "steps_ids": np.array([3, 1]),
        "steps_starts": np.array([0.5, 2.0]),
        "steps_ends": np.array([1.5, 4.0]),
    }
    loaded = load_feature_file(write_s3d(tmp_path / "a.npy", frames, steps))
    assert loaded.frames.dtype == np.float32 and np.array_equal(loaded.frames, frames)
    assert loaded.steps.ids.tolist() == [3, 1] and loaded.steps.ends.tolist() == [1.5, 4.0]


def test_raw_pickle_plain_npy_and_npz(tmp_path):
    frames = frames_for(2, 5, 3)
    with open(tmp_path / "raw.npy", "wb") as f:
        pickle.dump({"frames_features": frames.astype(np.float64)}, f, protocol=2)
    np.save(tmp_path / "plain.npy", frames)
    np.savez(tmp_path / "z.npz", frames_features=frames)
    for name in ("raw.npy", "plain.npy", "z.npz"):
        loaded = load_feature_file(tmp_path / name)
        assert np.array_equal(loaded.frames, frames) and loaded.steps is None, name


@pytest.mark.parametrize("wrapper", ["npy", "raw"])
def test_malicious_pickle_is_refused_before_it_runs(tmp_path, wrapper):
    marker = tmp_path / "ran"
    payload = {"frames_features": frames_for(0, 3, 2), "x": RunsCode(marker)}
    path = tmp_path / "evil.npy"
    if wrapper == "npy":
        np.save(path, np.array(payload, dtype=object), allow_pickle=True)
    else:
        path.write_bytes(pickle.dumps(payload))
    with pytest.raises(
        InputError, match=r"evil\.npy \[pickle\]: refused to unpickle global (posix|os)\.system"
    ):
        load_feature_file(path)
    assert not marker.exists()


def test_nan_names_the_frame(tmp_path):
    frames = frames_for(0, 6, 4)
    frames[4, 2] = np.inf
    with pytest.raises(
        InputError, match=r"bad\.npy \[frames_features\]: non-finite value inf at frame 4"
    ):
        load_feature_file(write_s3d(tmp_path / "bad.npy", frames))


@pytest.mark.parametrize(
    ("frames", "message"),
    [
        (np.zeros((4,), np.float32), r"shape \(4,\)"),
        (np.zeros((4, 2), np.int32), "dtype int32"),
        (np.zeros((0, 2), np.float32), "no frames"),
    ],
)
def test_bad_arrays_are_refused(tmp_path, frames, message):
    with pytest.raises(InputError, match=message):
        load_feature_file(write_s3d(tmp_path / "f.npy", frames))


def test_truncated_and_keyless_files(tmp_path):
    path = write_s3d(tmp_path / "t.npy", frames_for(0, 50, 8))
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(InputError, match=r"t\.npy: not a readable feature file"):
        load_feature_file(path)
    np.savez(tmp_path / "k.npz", a=np.zeros((2, 2)), b=np.zeros((2, 2)))
    with pytest.raises(InputError, match="no 'frames_features' among keys"):
        load_feature_file(tmp_path / "k.npz")
    steps = {"steps_ids": np.array([1]), "steps_starts": np.array([0.0])}
    with pytest.raises(InputError, match="missing"):
        load_feature_file(write_s3d(tmp_path / "s.npy", frames_for(0, 3, 2), steps))
