"""``feature_skim``: the layout it finds is what a whole load finds; ``copy_frames`` reads the
same rows and hashes the same file; a file changed in between is an error; edits never make it
disagree with the whole load."""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import xxhash
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.files.feature_skim import copy_frames, skim
from pipeline.files.released import feature_file_bytes
from pipeline.files.safe_load import load_feature_file
from schemas import InputError


def xxh3(data: bytes) -> str:
    """The digest copy_frames must return, spelled as the manifest records it."""
    return f"xxh3_128:{xxhash.xxh3_128_hexdigest(data)}"


STEPS = {"num_steps": 2, "steps_ids": [1, 2], "steps_starts": [0.5, 3], "steps_ends": [2, 9]}


@pytest.fixture(scope="module")
def long_frames(frames_for) -> np.ndarray:
    """40 frames of 16 floats, 2560 bytes: long enough to be stepped over."""
    return frames_for(2, 40, 16)


def _layouts(
    tmp_path: Path, long_frames: np.ndarray, write_s3d: Callable[..., Path]
) -> dict[str, tuple[Path, bool]]:
    """name -> (file, whether its frames can be copied straight: float32 C order in one string)."""
    files = {
        "s3d": (write_s3d(tmp_path / "s3d.npy", long_frames), True),
        "niv": (write_s3d(tmp_path / "niv.npy", long_frames, STEPS), True),
        "small": (
            write_s3d(tmp_path / "small.npy", long_frames[:3]),
            False,
        ),  # read, not stepped over
        "released": (tmp_path / "rel.npy", True),
        "plain": (tmp_path / "plain.npy", True),
        "float64": (tmp_path / "f8.npy", False),
        "fortran": (tmp_path / "fortran.npy", False),
        "npz": (tmp_path / "arrays.npz", False),
        "many-steps": (tmp_path / "many.npy", True),  # step arrays stepped over too: whole load
    }
    files["released"][0].write_bytes(feature_file_bytes(long_frames, STEPS))
    np.save(files["plain"][0], long_frames)
    np.save(files["float64"][0], long_frames.astype(np.float64))
    np.save(files["fortran"][0], np.asfortranarray(long_frames))
    np.savez(files["npz"][0], frames_features=long_frames)
    ids = np.arange(200)
    steps = {"steps_ids": ids, "steps_starts": ids * 1.0, "steps_ends": ids + 0.5}
    write_s3d(files["many-steps"][0], long_frames, steps)
    files["many-steps"] = (files["many-steps"][0], False)
    for protocol in (2, 3, 4, 5):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps({"frames_features": long_frames}, protocol=protocol))
        files[f"pickle-{protocol}"] = (path, protocol in (3, 4))  # 5: out-of-band style buffers
    return files


def _steps(loaded) -> list | None:
    return None if loaded.steps is None else [a.tolist() for a in vars(loaded.steps).values()]


def test_the_layout_is_the_whole_loads_and_the_copy_its_rows_and_hash(
    tmp_path, long_frames, write_s3d
):
    for name, (path, direct) in _layouts(tmp_path, long_frames, write_s3d).items():
        found, data = skim(str(path)), path.read_bytes()
        assert (found is not None) == direct, name
        if found is None:
            continue
        loaded = load_feature_file(path)
        assert (found.n_frames, found.dim, found.size) == (*loaded.frames.shape, len(data))
        assert _steps(found) == _steps(loaded), name
        at = np.frombuffer(data, "<f4", found.n_frames * found.dim, found.frames_at)
        assert np.array_equal(at.reshape(loaded.frames.shape), loaded.frames)
        assert found.same_as(skim(str(path), data))  # from the bytes in memory: the same
        for lo, hi in ((0, 40), (0, 1), (7, 23), (39, 40)):
            rows = np.empty((hi - lo, found.dim), np.float32)
            assert copy_frames(str(path), found, rows, lo) == xxh3(data)
            assert np.array_equal(rows, loaded.frames[lo:hi]), (name, lo, hi)


def _copy(path: Path, found, lo: int = 0, n: int = 40) -> str:
    return copy_frames(str(path), found, np.empty((n, found.dim), np.float32), lo)


def test_a_file_changed_after_its_skim_is_an_error(tmp_path, long_frames, write_s3d):
    path = write_s3d(tmp_path / "v.npy", long_frames, STEPS)
    found = skim(str(path))
    assert found is not None
    write_s3d(path, long_frames[:39], STEPS)  # shorter
    with pytest.raises(InputError, match=r"v\.npy \[frames_features\]: changed during import"):
        _copy(path, found)
    write_s3d(path, long_frames, {**STEPS, "steps_ids": [1, 3]})  # same size, other steps
    assert path.stat().st_size == found.size
    with pytest.raises(InputError, match="changed during import"):
        _copy(path, found)
    other = long_frames + 1
    write_s3d(path, other, STEPS)  # other frames, same layout: copied, and hashed as they are
    rows = np.empty((40, 16), np.float32)
    assert copy_frames(str(path), found, rows, 0) == xxh3(path.read_bytes())
    assert np.array_equal(rows, other)


def test_a_non_finite_frame_is_named_by_its_row_in_the_file(tmp_path, long_frames, write_s3d):
    frames = long_frames.copy()
    frames[30, 5] = np.inf
    path = write_s3d(tmp_path / "v.npy", frames)
    found = skim(str(path))
    assert found is not None  # the skim reads no frame: the copy checks them
    assert _copy(path, found, 0, 30)  # rows before it are fine
    with pytest.raises(InputError, match=r"\[frames_features\]: non-finite value inf at frame 30 "):
        _copy(path, found, 20, 20)


EDIT = st.tuples(
    st.sampled_from(["flip", "insert", "delete"]),
    st.floats(0, 1, exclude_max=True),
    st.integers(0, 255),
)


@settings(max_examples=300, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(edits=st.lists(EDIT, min_size=1, max_size=3), head=st.booleans(), framed=st.booleans())
def test_edited_files_skim_as_they_load(tmp_path, long_frames, write_s3d, edits, head, framed):
    """Byte edits (half of them in the first 200 bytes, where the structure is) of a released
    file (protocol 3) or of ``np.save``'s (protocol 4, the frames inside a frame): a skim is None
    or agrees with the whole load, and its copy gives the whole load's rows or its error."""
    if framed:
        data = bytearray(write_s3d(tmp_path / "saved.npy", long_frames, STEPS).read_bytes())
    else:
        data = bytearray(feature_file_bytes(long_frames, STEPS))
    for kind, where, value in edits:
        at = int(where * (200 if head else len(data)))
        if kind == "flip":
            data[at] = value
        elif kind == "insert":
            data.insert(at, value)
        else:
            del data[at]
    path = tmp_path / "v.npy"
    path.write_bytes(bytes(data))
    found = skim(str(path))
    if found is None:
        return
    try:
        loaded = load_feature_file(path)
    except InputError as exc:
        assert "non-finite" in str(exc), exc  # the skim reads no frame, the copy checks them
        with pytest.raises(InputError, match="non-finite"):
            _copy(path, found, 0, found.n_frames)
        return
    assert (found.n_frames, found.dim) == loaded.frames.shape and _steps(found) == _steps(loaded)
    rows = np.empty(loaded.frames.shape, np.float32)
    copy_frames(str(path), found, rows, 0)
    assert np.array_equal(rows, loaded.frames)


def test_a_skim_is_reused_for_a_file_of_its_size_only_with_the_same_other_bytes(
    tmp_path, long_frames
):
    """A scan's remembered skim serves a file of the same size with other frames; the same size
    with a shape of other numbers ([80, 8] for [40, 16]: two bytes) is parsed as itself."""
    parsed: dict = {}
    first = skim(str(_write(tmp_path / "a.npy", feature_file_bytes(long_frames))), parsed=parsed)
    assert first is not None and parsed == {first.size: first}
    other = _write(tmp_path / "b.npy", feature_file_bytes(long_frames + 1))
    assert skim(str(other), parsed=parsed) is first
    data = feature_file_bytes(long_frames)
    assert data.count(b"K(K\x10") == 1  # the shape (40, 16), one BININT1 each
    reshaped = _write(tmp_path / "c.npy", data.replace(b"K(K\x10", b"KPK\x08"))
    found = skim(str(reshaped), parsed=parsed)
    assert found is not None and (found.n_frames, found.dim) == (80, 8)
    assert found.same_as(skim(str(reshaped)))


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@settings(max_examples=200, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1),
    head=st.booleans(),
)
def test_flipped_bytes_skim_alike_with_and_without_a_remembered_skim(
    tmp_path, long_frames, flips, head
):
    """Byte flips (the size kept; half in the first 200 bytes) of a released file without
    steps, skimmed after the original by the same scan: as a skim of the file alone."""
    original = feature_file_bytes(long_frames)
    parsed: dict = {}
    assert skim(str(_write(tmp_path / "a.npy", original)), parsed=parsed) is not None
    data = bytearray(original)
    for where, value in flips:
        data[int(where * (200 if head else len(data)))] = value
    path = _write(tmp_path / "v.npy", bytes(data))
    alone, reused = skim(str(path)), skim(str(path), parsed=parsed)
    assert (alone is None) == (reused is None)
    assert alone is None or alone.same_as(reused)
