"""The restricted loader: real feature formats load; anything that would run code is refused.

Hand-built hostile pickles driven through the CLIs are in ``tests/security``; here are the
formats numpy really writes and the ``.npy``/``.npz`` checks made before anything is allocated.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile

import numpy as np
import pytest

from pipeline.files.safe_load import load_feature_file, load_object
from schemas import InputError


@pytest.fixture
def values(frames_for) -> dict:
    """Every kind of value numpy and pickle write for a dict of arrays, strings and containers."""
    return {
        "frames_features": frames_for(0, 3, 2),
        "i64": np.int64(2),
        "f32": np.float32(1.5),
        "ids": np.array([1, 2]),
        "str": np.str_("x"),
        "bytes": b"\x00\xff",
        "unicode": np.array(["grasp", "insert"]),
        "objects": np.array([["a", 1], [None, {"k": 2.5}]], dtype=object),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "record": np.zeros(2, [("a", "f4"), ("b", "i2")]),
        "big_endian": np.arange(3, dtype=">i4"),
        "dtype": np.dtype("f4"),
        "ordered": collections.OrderedDict(a=1),
        "set": {1, 2},
        "frozenset": frozenset({3}),
        "bytearray": bytearray(b"ab"),
        "complex": 1 + 2j,
        "nested": [(1, "two"), {"three": [4.0]}],
    }


def test_pickled_dict_npy_with_steps(tmp_path, frames_for, write_s3d):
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


def test_raw_pickle_plain_npy_and_npz(tmp_path, frames_for):
    frames = frames_for(2, 5, 3)
    with open(tmp_path / "raw.npy", "wb") as f:
        pickle.dump({"frames_features": frames.astype(np.float64)}, f, protocol=2)
    np.save(tmp_path / "plain.npy", frames)
    np.savez(tmp_path / "z.npz", frames_features=frames)
    for name in ("raw.npy", "plain.npy", "z.npz"):
        loaded = load_feature_file(tmp_path / name)
        assert np.array_equal(loaded.frames, frames) and loaded.steps is None, name


@pytest.mark.parametrize("wrapper", ["npy", "raw"])
def test_malicious_pickle_is_refused_before_it_runs(tmp_path, wrapper, frames_for, runs_code):
    marker = tmp_path / "ran"
    payload = {"frames_features": frames_for(0, 3, 2), "x": runs_code(marker)}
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


def test_nan_names_the_frame(tmp_path, frames_for, write_s3d):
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
def test_bad_arrays_are_refused(tmp_path, frames, message, write_s3d):
    with pytest.raises(InputError, match=message):
        load_feature_file(write_s3d(tmp_path / "f.npy", frames))


def test_truncated_and_keyless_files(tmp_path, write_s3d, frames_for):
    path = write_s3d(tmp_path / "t.npy", frames_for(0, 50, 8))
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(
        InputError, match=r"t\.npy: not a readable pickle, \.npy or \.npz \(UnpicklingError"
    ):
        load_feature_file(path)
    np.savez(tmp_path / "k.npz", a=np.zeros((2, 2)), b=np.zeros((2, 2)))
    with pytest.raises(InputError, match="no 'frames_features' among keys"):
        load_feature_file(tmp_path / "k.npz")
    steps = {"steps_ids": np.array([1]), "steps_starts": np.array([0.0])}
    with pytest.raises(InputError, match="missing"):
        load_feature_file(write_s3d(tmp_path / "s.npy", frames_for(0, 3, 2), steps))


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_every_protocol_of_real_values_loads_as_pickle_would(protocol, values):
    data = pickle.dumps(values, protocol=protocol)
    loaded, reference = load_object("p.pkl", data), pickle.loads(data)
    assert loaded.keys() == reference.keys()
    for key, expected in reference.items():
        assert type(loaded[key]) is type(expected), key
        if isinstance(expected, np.ndarray):
            assert loaded[key].dtype == expected.dtype and loaded[key].shape == expected.shape
            assert loaded[key].tolist() == expected.tolist(), key
        else:
            assert loaded[key] == expected, key


def test_np_save_of_a_dict_and_of_an_object_word_list(tmp_path, values):
    np.save(tmp_path / "d.npy", np.array(values, dtype=object), allow_pickle=True)
    assert sorted(load_object(tmp_path / "d.npy")) == sorted(values)
    words = np.array(["pour", "water"], dtype=object)
    np.save(tmp_path / "w.npy", words, allow_pickle=True)
    assert load_object(tmp_path / "w.npy").tolist() == ["pour", "water"]


def test_plain_arrays_round_trip_writable(tmp_path):
    array = np.asfortranarray(np.arange(12, dtype=np.float32).reshape(3, 4))
    np.save(tmp_path / "f.npy", array)
    loaded = load_object(tmp_path / "f.npy")
    assert np.array_equal(loaded, array) and loaded.flags.writeable
    np.savez_compressed(tmp_path / "z.npz", a=array, b=np.zeros((0, 5)))
    both = load_object(tmp_path / "z.npz", unpickle_ok=False)
    assert np.array_equal(both["a"], array) and both["b"].shape == (0, 5)


def _npy(header: dict, body: bytes) -> bytes:
    f = io.BytesIO()
    np.lib.format.write_array_header_1_0(f, header)
    return f.getvalue() + body  # the header writer writes the magic too


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            _npy({"descr": "<f4", "fortran_order": False, "shape": (10**12, 512)}, b"\0" * 64),
            r"\[header\]: header says shape \(1000000000000, 512\) of float32 "
            r"\(2048000000000000 bytes\) but 64 bytes follow it",
        ),
        (
            _npy({"descr": "<f8", "fortran_order": False, "shape": (4, 4)}, b"\0" * 127),
            r"\[header\]: header says shape \(4, 4\) of float64 \(128 bytes\) but 127",
        ),
        (np.lib.format.magic(1, 0) + b"\x10\x00{'descr': '<f4'", r"\[header\]: unreadable"),
        (np.lib.format.magic(9, 0) + b"\x00" * 16, r"\[header\]: .npy format version"),
        (  # numpy's header filter tokenizes it: an unclosed bracket is a TokenError
            _npy({"descr": "|O", "fortran_order": False, "shape": ()}, b"").replace(b"F", b")"),
            r"\[header\]: unreadable .npy header \(TokenError",
        ),
        (b"\x93NUMPY", r"\[header\]: unreadable .npy header"),
        (b"\x00garbage bytes\xff" * 8, r"x\.npy: not a readable pickle"),
        (b"", r"x\.npy: not a readable pickle"),
    ],
    ids=[
        "absurd-shape",
        "truncated",
        "bad-header",
        "version",
        "unclosed",
        "magic-only",
        "garbage",
        "empty",
    ],  # fmt: skip
)
def test_bad_npy_is_one_input_error_before_allocating(data, message):
    with pytest.raises(InputError, match=message) as raised:
        load_object("x.npy", data)
    assert "\n" not in str(raised.value)


def _npz(members: dict[str, bytes], compression=zipfile.ZIP_STORED) -> bytes:
    f = io.BytesIO()
    with zipfile.ZipFile(f, "w", compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return f.getvalue()


def _npy_of(array: np.ndarray) -> bytes:
    f = io.BytesIO()
    np.save(f, array, allow_pickle=True)
    return f.getvalue()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            _npz({"a.npy": _npy_of(np.zeros(2)), "obj.npy": _npy_of(np.array([{}], object))}),
            r"z\.npz \[obj\.npy\]: an object array \(a pickle\) is refused inside an \.npz",
        ),
        (_npz({"a.npy": _npy_of(np.zeros((40, 40)))})[:-300], r"z\.npz \[zip\]: not a readable"),
        (_npz({"notes.txt": b"hello"}), r"z\.npz \[notes\.txt\]: not an \.npy member"),
        (
            _npz({"a.npy": _npy_of(np.zeros((100, 100)))[:-8]}, zipfile.ZIP_DEFLATED),
            r"z\.npz \[a\.npy\]: header says shape \(100, 100\)",
        ),
        (b"PK\x03\x04" + b"\x00" * 40, r"z\.npz \[zip\]: not a readable \.npz"),
    ],
    ids=["object-member", "truncated-zip", "foreign-member", "truncated-member", "garbage-zip"],
)
def test_bad_npz_names_the_member(data, message):
    with pytest.raises(InputError, match=message):
        load_object("z.npz", data)


def test_npz_member_claiming_more_than_deflate_can_hold():
    data = bytearray(_npz({"a.npy": _npy_of(np.zeros(4))}, zipfile.ZIP_DEFLATED))
    info = zipfile.ZipFile(io.BytesIO(bytes(data))).infolist()[0]
    central = data.rindex(b"PK\x01\x02")  # the central directory's uncompressed size field
    data[central + 24 : central + 28] = (10**9).to_bytes(4, "little")
    with pytest.raises(
        InputError, match=rf"\[a\.npy\]: declares 1000000000 bytes from {info.compress_size}"
    ):
        load_object("z.npz", bytes(data))


def test_embeddings_and_plain_only_loads_refuse_pickles(tmp_path):
    np.save(
        tmp_path / "o.npy", np.array({"emb": np.zeros((2, 2))}, dtype=object), allow_pickle=True
    )
    with pytest.raises(
        InputError, match=r"o\.npy \[header\]: an object array \(a pickle\) is refused here"
    ):
        load_object(tmp_path / "o.npy", unpickle_ok=False)
    (tmp_path / "p.pkl").write_bytes(pickle.dumps({"emb": 1}))
    with pytest.raises(InputError, match="pickles are not accepted here"):
        load_object(tmp_path / "p.pkl", unpickle_ok=False)


@pytest.mark.parametrize(
    ("steps", "message"),
    [
        (
            {"steps_ids": np.array(["a"]), "steps_starts": [0.0], "steps_ends": [1.0]},
            r"\[steps_ids\]: expected numbers, found <U1",
        ),
        (
            {"steps_ids": [1], "steps_starts": [np.nan], "steps_ends": [1.0]},
            r"\[steps_starts\]: non-finite",
        ),
        (
            {"steps_ids": [1.5], "steps_starts": [0.0], "steps_ends": [1.0]},
            r"\[steps_ids\]: non-integer",
        ),
        (
            {"steps_ids": [1], "steps_starts": [0.0], "steps_ends": {"x": 1}},
            r"\[steps_ends\]: expected numbers, found dict",
        ),
        (
            {"num_steps": [1, 2], "steps_ids": [1], "steps_starts": [0.0], "steps_ends": [1.0]},
            r"\[num_steps\]: num_steps \[1, 2\] but 1 steps",
        ),
    ],
    ids=["str-ids", "nan-start", "fractional-id", "dict-ends", "vector-num-steps"],
)
def test_bad_step_arrays_name_the_field(tmp_path, steps, message, write_s3d, frames_for):
    with pytest.raises(InputError, match=message):
        load_feature_file(write_s3d(tmp_path / "s.npy", frames_for(0, 3, 2), steps))
