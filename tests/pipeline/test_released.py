"""Feature files in the released archives' byte format (``pipeline.files.released``).

The peers index ``np.load(path, allow_pickle=True)["frames_features"]``: that must work on what
``simulate`` writes, numpy 1 must be able to resolve every global in it, and ``features import``
reads it (and the object ``.npy`` of older simulations) through the restricted loader.
"""

from __future__ import annotations

import io
import pickletools

import numpy as np
import pytest

from pipeline.files.released import feature_file_bytes, write_feature_file
from pipeline.files.safe_load import load_feature_file

STEPS = {
    "num_steps": 2,
    "steps_ids": np.array([3, 1]),
    "steps_starts": np.array([0.5, 2.0]),
    "steps_ends": np.array([1.5, 4.0]),
}


def _globals(data: bytes) -> list[str]:
    return [str(arg) for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"]


def test_the_peers_loader_indexes_it_by_key(tmp_path, frames_for):
    frames = frames_for(0, 5, 4)
    path = write_feature_file(tmp_path / "23521_vid.npy", frames, STEPS)
    loaded = np.load(path, allow_pickle=True)  # PDPP's, SCHEMA's and KEPP's own call
    np.testing.assert_array_equal(loaded["frames_features"], frames)
    assert loaded["frames_features"].dtype == np.float32
    assert loaded["num_steps"] == 2 and loaded["steps_ids"].tolist() == [3, 1]


def test_bytes_are_a_plain_protocol_3_pickle_with_numpy_1_globals(frames_for):
    data = feature_file_bytes(frames_for(1, 3, 2))
    assert data[:2] == b"\x80\x03" and not data.startswith(b"\x93NUMPY")
    names = _globals(data)
    assert "numpy.core.multiarray _reconstruct" in names
    assert not any(name.startswith("numpy._core") for name in names)  # numpy 1 has no _core
    assert feature_file_bytes(frames_for(1, 3, 2)) == data  # reproducible


def test_frames_are_stored_as_float32_rows():
    with pytest.raises(ValueError, match=r"frames must be \[n, D\]"):
        feature_file_bytes(np.zeros(3))
    data = feature_file_bytes(np.ones((2, 3), np.float64))
    assert np.load(io.BytesIO(data), allow_pickle=True)["frames_features"].dtype == np.float32


@pytest.mark.parametrize("released", [True, False], ids=["raw pickle", "object npy"])
def test_features_import_reads_both_formats_through_the_safe_loader(
    tmp_path, released, frames_for, write_s3d
):
    frames = frames_for(2, 6, 3)
    path = tmp_path / "v.npy"
    if released:
        write_feature_file(path, frames, STEPS)
    else:  # what simulate wrote before: np.save of a dict, a 0-d object array
        write_s3d(path, frames, STEPS)
    loaded = load_feature_file(path)
    np.testing.assert_array_equal(loaded.frames, frames)
    assert loaded.steps is not None and loaded.steps.ids.tolist() == [3, 1]
