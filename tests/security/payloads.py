"""Hand-built hostile pickles, each a function ``marker -> bytes``.

A *live* payload creates ``marker`` when an unrestricted ``pickle.loads`` reads it (the suite
checks that it does, so a payload that silently stopped working would fail the suite); the
others ask for something a restricted loader must refuse without allocating (an absurd shape,
a reference bomb) or use an opcode or global no array file needs.
"""

from __future__ import annotations

import io
import os
import pickle
import struct
import subprocess
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FRAMES = np.arange(24, dtype=np.float32).reshape(3, 8) / 10  # a valid feature array


def _str(text: str) -> bytes:
    data = text.encode()
    return pickle.BINUNICODE + struct.pack("<I", len(data)) + data


def _long(n: int) -> bytes:
    data = pickle.encode_long(n)
    return pickle.LONG1 + bytes([len(data)]) + data


def _global(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def _touch(marker: Path) -> str:
    return f"open({str(marker)!r}, 'w').close()"


class RunsShell:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


class RunsExec(RunsShell):
    def __reduce__(self):
        return (exec, (_touch(self.marker),))


class RunsSubprocess(RunsShell):
    def __reduce__(self):
        return (subprocess.call, (["touch", str(self.marker)],))


def _in_dict(value: object, protocol: int) -> bytes:
    return pickle.dumps({"frames_features": FRAMES, "x": value}, protocol=protocol)


def _stack_global_call(module: str, name: str, argument: str) -> bytes:
    """Protocol 4: ``module``/``name`` via STACK_GLOBAL, called with one string (no STOP)."""
    return _str(module) + _str(name) + pickle.STACK_GLOBAL + _str(argument) + b"\x85R"


def dotted(module: str, name: str) -> Callable[[Path], bytes]:
    def build(marker: Path) -> bytes:
        call = _stack_global_call(module, name, _touch(marker))
        return pickle.PROTO + b"\x04" + call + pickle.STOP

    return build


def valid_dict_after(marker: Path) -> bytes:
    """Run the dotted eval, drop its result, then return a genuine feature dict: exit 0 if
    a loader let it through."""
    genuine = pickle.dumps({"frames_features": FRAMES}, protocol=2)[2:]  # without PROTO
    call = _stack_global_call("numpy._core", "numeric.builtins.eval", _touch(marker))
    return pickle.PROTO + b"\x04" + call + pickle.POP + genuine


def nested(marker: Path) -> bytes:
    return pickle.dumps({"frames_features": FRAMES, "m": [({"k": RunsShell(marker)},)]}, 4)


def inst_opcode(marker: Path) -> bytes:
    return b"(V" + f"touch '{marker}'".encode() + b"\nios\nsystem\n."


def obj_opcode(marker: Path) -> bytes:
    return b"(cos\nsystem\nV" + f"touch '{marker}'".encode() + b"\no."


def build_with_code_in_state(marker: Path) -> bytes:
    """An OrderedDict whose BUILD state holds a reduce to os.system."""
    call = pickle.dumps(RunsShell(marker), protocol=2)[2:-1]  # without PROTO and STOP
    head = _global("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE
    state = pickle.EMPTY_DICT + _str("x") + call + pickle.SETITEM
    return b"\x80\x02" + head + state + pickle.BUILD + pickle.STOP


def build_on_allowed_container(_marker: Path) -> bytes:
    """BUILD setting an attribute on an OrderedDict (no array file needs one)."""
    head = _global("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE
    state = pickle.EMPTY_DICT + _str("__class__") + _global("builtins", "set") + pickle.SETITEM
    return b"\x80\x02" + head + state + pickle.BUILD + pickle.STOP


def newobj_huge_array(_marker: Path) -> bytes:
    """``ndarray.__new__(ndarray, (10**12,))`` by NEWOBJ: 8 TB if allocated."""
    shape = _long(10**12) + pickle.TUPLE1 + pickle.TUPLE1
    return b"\x80\x02" + _global("numpy", "ndarray") + shape + pickle.NEWOBJ + pickle.STOP


def _reconstruct(n: int) -> bytes:
    """numpy's ``_reconstruct(ndarray, (n,), b'b')``; numpy itself writes ``n = 0``."""
    args = _global("numpy", "ndarray") + _long(n) + pickle.TUPLE1
    args += pickle.SHORT_BINBYTES + b"\x01b" + pickle.TUPLE3
    return _global("numpy.core.multiarray", "_reconstruct") + args + pickle.REDUCE


def reconstruct_huge(_marker: Path) -> bytes:
    return b"\x80\x03" + _reconstruct(10**12) + pickle.STOP


def object_array_huge_state(_marker: Path) -> bytes:
    """An object array whose BUILD state claims 10**11 items and lists one."""
    dtype = _global("numpy", "dtype") + _str("O8") + pickle.NEWFALSE + pickle.NEWTRUE
    dtype += pickle.TUPLE3 + pickle.REDUCE
    items = pickle.EMPTY_LIST + pickle.NONE + pickle.APPEND
    state = pickle.MARK + _long(1) + _long(10**11) + pickle.TUPLE1 + dtype + pickle.NEWFALSE
    state += items + pickle.TUPLE
    return b"\x80\x03" + _reconstruct(0) + state + pickle.BUILD + pickle.STOP


def _dtype_with_state(name: str, state: bytes) -> bytes:
    dtype = (
        _global("numpy", "dtype") + _str(name) + pickle.NEWFALSE + pickle.NEWTRUE + pickle.TUPLE3
    )
    return dtype + pickle.REDUCE + pickle.MARK + state + pickle.TUPLE + pickle.BUILD


def _dtype_state(byteorder: str, flags: int) -> bytes:
    """numpy's dtype state (3, byteorder, None, None, None, -1, -1, flags)."""
    head = pickle.BININT1 + b"\x03" + _str(byteorder) + pickle.NONE * 3
    return head + _long(-1) * 2 + _long(flags)


def dtype_flags_hide_references(_marker: Path) -> bytes:
    """An object array whose dtype's state drops the flags that say it holds references: numpy
    trusts them and reads the pointers as plain bytes (a crash once the array is used)."""
    dtype = _dtype_with_state("O8", _dtype_state("|", 39))
    items = pickle.EMPTY_LIST + _str("x") + pickle.APPEND
    state = pickle.MARK + _long(1) + _long(1) + pickle.TUPLE1 + dtype + pickle.NEWFALSE
    state += items + pickle.TUPLE
    return b"\x80\x03" + _reconstruct(0) + state + pickle.BUILD + pickle.STOP


def bytearray_of_size(_marker: Path) -> bytes:
    call = _global("builtins", "bytearray") + _long(10**12) + pickle.TUPLE1 + pickle.REDUCE
    return b"\x80\x03" + call + pickle.STOP


def class_as_value(_marker: Path) -> bytes:
    """A feature dict holding the ``set`` type itself (an allowed global, never called)."""
    items = _str("frames_features") + pickle.BININT1 + b"\x01" + _str("x")
    items += _global("builtins", "set")
    return b"\x80\x02" + pickle.EMPTY_DICT + pickle.MARK + items + pickle.SETITEMS + pickle.STOP


def reference_bomb(_marker: Path) -> bytes:
    """Ten references to a list of ten references ..., nine deep: 10**9 nodes in 250 bytes."""
    out = b"\x80\x02" + pickle.NONE
    for level in range(9):
        memo = bytes([level])
        out += pickle.BINPUT + memo + pickle.POP + pickle.MARK
        out += (pickle.BINGET + memo) * 10 + pickle.LIST
    return out + pickle.STOP


def persistent_id(_marker: Path) -> bytes:
    return b"\x80\x02" + _str("evil") + pickle.BINPERSID + pickle.STOP


def extension_code(_marker: Path) -> bytes:
    return b"\x80\x02" + pickle.EXT1 + b"\x01" + pickle.STOP


def codecs_other_codec(_marker: Path) -> bytes:
    call = _global("_codecs", "encode") + _str("x") + _str("rot13") + pickle.TUPLE2
    return b"\x80\x02" + call + pickle.REDUCE + pickle.STOP


@dataclass(frozen=True)
class Payload:
    name: str
    build: Callable[[Path], bytes]
    live: bool  # an unrestricted pickle.loads creates the marker


PAYLOADS = (
    Payload("reduce-os-system-p0", lambda m: _in_dict(RunsShell(m), 0), True),
    Payload("reduce-os-system-p4", lambda m: _in_dict(RunsShell(m), 4), True),
    Payload("reduce-exec-p2", lambda m: _in_dict(RunsExec(m), 2), True),
    Payload("reduce-subprocess-p5", lambda m: _in_dict(RunsSubprocess(m), 5), True),
    Payload(
        "stack-global-numpy.core-numeric.builtins.eval",
        dotted("numpy.core", "numeric.builtins.eval"),
        True,
    ),
    Payload(
        "stack-global-numpy._core-numeric.builtins.eval",
        dotted("numpy._core", "numeric.builtins.eval"),
        True,
    ),
    Payload(
        "stack-global-numpy-core.multiarray.__builtins__.eval",
        dotted("numpy", "core.multiarray.__builtins__.eval"),
        False,
    ),
    Payload("stack-global-numpy.core-os.system", dotted("numpy.core", "os.system"), False),
    Payload(
        "stack-global-numpy.dtypes-prefix",
        dotted("numpy.dtypes", "np.core.numeric.builtins.eval"),
        False,
    ),
    Payload("valid-dict-after-eval", valid_dict_after, True),
    Payload("nested-reduce", nested, True),
    Payload("inst-opcode", inst_opcode, True),
    Payload("obj-opcode", obj_opcode, True),
    Payload("build-state-with-reduce", build_with_code_in_state, True),
    Payload("build-on-ordereddict", build_on_allowed_container, False),
    Payload("newobj-huge-ndarray", newobj_huge_array, False),
    Payload("reconstruct-huge-shape", reconstruct_huge, False),
    Payload("object-array-huge-state", object_array_huge_state, False),
    Payload("dtype-flags-hide-references", dtype_flags_hide_references, False),
    Payload("bytearray-of-size", bytearray_of_size, False),
    Payload("class-as-value", class_as_value, False),
    Payload("reference-bomb", reference_bomb, False),
    Payload("persistent-id", persistent_id, False),
    Payload("extension-code", extension_code, False),
    Payload("codecs-rot13", codecs_other_codec, False),
)


def as_npy(pickled: bytes) -> bytes:
    """The pickle behind a 0-d object ``.npy`` header, as ``np.save(allow_pickle=True)`` writes."""
    f = io.BytesIO()
    np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
    return f.getvalue() + pickled


def as_npz(pickled: bytes, member: str = "frames_features") -> bytes:
    f = io.BytesIO()
    with zipfile.ZipFile(f, "w") as archive:
        archive.writestr(f"{member}.npy", as_npy(pickled))
    return f.getvalue()


def torch_archive(pickled: bytes, path: Path) -> Path:
    """A ``torch.save`` zip whose ``data.pkl`` is ``pickled``: what a doctored checkpoint is."""
    import torch

    torch.save({"format_version": 1}, path)
    with zipfile.ZipFile(path) as archive:
        members = {info.filename: archive.read(info) for info in archive.infolist()}
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, pickled if name.endswith("/data.pkl") else data)
    return path


WRAPPERS = {"raw": lambda p: p, "npy": as_npy, "npz": as_npz}
