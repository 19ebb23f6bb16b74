"""A pickle reader that builds numpy arrays and plain containers, and nothing else.

``RestrictedUnpickler`` resolves a global only from ``ALLOWED``, an exact table of
``(module, name)`` pairs, imports nothing and lacks the opcodes that build other objects; the
loaded object is then walked, bounded by the pickle's size. Details:
docs/reliability.md#hostile-files.
"""

from __future__ import annotations

import collections
import importlib
import math
import pickle
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from schemas import InputError

FIELD = "pickle"


def _numpy_core(module: str, name: str) -> Any:
    """``numpy._core.<module>.<name>`` (numpy 2) or ``numpy.core.<module>.<name>`` (numpy 1)."""
    for core in ("numpy._core", "numpy.core"):
        try:
            return getattr(importlib.import_module(f"{core}.{module}"), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"numpy has no {module}.{name}")


class _NdarrayClass:
    """Stands in for ``numpy.ndarray`` in a pickle: only ``_reconstruct`` may use it."""

    def __repr__(self) -> str:
        return "numpy.ndarray"


class Refused(TypeError):
    """A call or state that no array file needs (raised inside the unpickler)."""


class Readable(Protocol):
    """What the unpickler reads a pickle from (a file, ``BytesIO``, ``safe_load``'s window)."""

    def read(self, n: int, /) -> bytes: ...

    def readline(self) -> bytes: ...


NDARRAY = _NdarrayClass()
_real_reconstruct = _numpy_core("multiarray", "_reconstruct")


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    """numpy's ``_reconstruct(ndarray, (0,), b'b')``: an empty array that ``BUILD`` fills."""
    if subtype is not NDARRAY:
        raise Refused(f"_reconstruct of {subtype!r}, expected numpy.ndarray")
    if not isinstance(shape, tuple) or math.prod(_dims(shape)) != 0:
        raise Refused(f"_reconstruct shape {shape!r}: numpy writes an empty placeholder")
    return _real_reconstruct(np.ndarray, shape, dtype)


def _encode(text: Any, encoding: Any = "utf-8") -> bytes:
    """``_codecs.encode(str, 'latin1')``: how protocols 0-2 spell a ``bytes`` object."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise Refused(f"_codecs.encode({type(text).__name__}, {encoding!r}): not a bytes object")
    return text.encode("latin1")


def _check_dtype_state(inst: np.dtype, state: Any) -> None:
    """A dtype's state may only be one numpy itself gives the dtype it describes (in either byte
    order): numpy trusts a state's flags and sizes, and flags that hide an object dtype's
    references make it read pointers as plain bytes (a crash, or worse)."""
    if not isinstance(state, tuple) or len(state) not in (8, 9):
        raise Refused("dtype state is not numpy's (version, byteorder, ..., flags[, unit])")
    try:
        own = _described(inst, state).__reduce__()[2]
        swapped = (own[0], {"<": ">", ">": "<"}.get(own[1], own[1]), *own[2:])
        consistent = state in (own, swapped)
    except Exception:  # noqa: BLE001  # a description numpy cannot build
        consistent = False
    if not consistent:
        raise Refused(f"dtype state {str(state)[:80]} is not one numpy gives {inst}")


def _described(inst: np.dtype, state: tuple) -> np.dtype:
    """The dtype numpy builds from what ``state`` describes: ``inst`` itself, a datetime unit,
    its sub-array, or its fields (aligned or packed, as its flags say)."""
    _version, _order, subdescr, names, fields, elsize, _alignment, flags = state[:8]
    if len(state) == 9:  # version 4: a datetime's (metadata, (unit, count, 1, 1))
        unit, count = state[8][1][:2]
        return np.dtype(f"{inst.char}8[{int(count)}{unit.decode('ascii')}]")
    if subdescr is not None:
        return np.dtype((subdescr[0], subdescr[1]))
    if names is None:
        return inst
    spec: Any = {  # numpy's stubs type a dict spec loosely
        "names": list(names),
        "formats": [fields[name][0] for name in names],
        "offsets": [fields[name][1] for name in names],
        "titles": [fields[name][2] if len(fields[name]) > 2 else None for name in names],
        "itemsize": elsize,
    }
    return np.dtype(spec, align=bool(flags & 0x80))  # NPY_ALIGNED_STRUCT


def _bytearray(*args: Any) -> bytearray:
    """``bytearray(bytes)`` or ``bytearray(str, encoding)``; never ``bytearray(size)``."""
    if not args or not isinstance(args[0], (bytes, str)):
        raise Refused("bytearray of something other than bytes (a size?)")
    return bytearray(*args)


def _builtins(name: str, value: Any) -> dict[tuple[str, str], Any]:
    return {("builtins", name): value, ("__builtin__", name): value}  # protocols 0-2: __builtin__


ALLOWED: dict[tuple[str, str], Any] = {
    **{
        (f"{core}.{module}", name): value
        for core in ("numpy.core", "numpy._core")
        for module, name, value in (
            ("multiarray", "_reconstruct", _reconstruct),
            ("multiarray", "scalar", _numpy_core("multiarray", "scalar")),
            ("numeric", "_frombuffer", _numpy_core("numeric", "_frombuffer")),  # protocol 5
        )
    },
    ("numpy", "ndarray"): NDARRAY,
    ("numpy", "dtype"): np.dtype,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _encode,
    **_builtins("set", set),
    **_builtins("frozenset", frozenset),
    **_builtins("bytearray", _bytearray),
    **_builtins("complex", complex),
}

_REFUSED_OPCODES = {
    "INST": pickle.INST,
    "OBJ": pickle.OBJ,
    "NEWOBJ": pickle.NEWOBJ,
    "NEWOBJ_EX": pickle.NEWOBJ_EX,
    "PERSID": pickle.PERSID,
    "BINPERSID": pickle.BINPERSID,
    "EXT1": pickle.EXT1,
    "EXT2": pickle.EXT2,
    "EXT4": pickle.EXT4,
}
_LEAVES = (str, bytes, bytearray, int, float, complex, bool, type(None), np.generic, np.dtype)
_CONTAINERS = (dict, list, tuple, set, frozenset)


def _dims(shape: tuple) -> tuple[int, ...]:
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise Refused(f"shape {shape!r} is not a tuple of sizes")
    return shape


def _check_array_state(state: Any) -> None:
    """``ndarray.__setstate__``'s argument must carry exactly the data its shape claims."""
    if not isinstance(state, tuple) or len(state) not in (4, 5):
        raise Refused("array state is not (version, shape, dtype, fortran, data)")
    shape, dtype, _fortran, data = state[-4:]
    if not isinstance(shape, tuple) or not isinstance(dtype, np.dtype):
        raise Refused("array state has no shape tuple and dtype")
    count = math.prod(_dims(shape))
    if dtype.hasobject:
        if dtype != np.dtype(object) or not isinstance(data, list) or len(data) != count:
            raise Refused(f"object array state of shape {shape} without {count} listed items")
    elif not isinstance(data, (bytes, bytearray, str)) or len(data) != count * dtype.itemsize:
        raise Refused(f"array state data does not hold shape {shape} of {dtype}")


def _refusing(opcode: str) -> Callable[[Any], None]:
    """The dispatch entry of a refused opcode (called with the unpickler)."""
    return lambda unpickler: unpickler._refuse_opcode(opcode)


class RestrictedUnpickler(pickle._Unpickler):
    """Unpickle ``file`` (read from ``path``) admitting only ``ALLOWED`` (module docstring)."""

    dispatch = dict(pickle._Unpickler.dispatch)
    stack: list[Any]  # the pure-Python unpickler's value stack (typeshed leaves it out)

    def __init__(self, file: Readable, path: str):
        super().__init__(file, encoding="latin1")  # latin1: py2-era numpy pickles
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        if "." in name:
            raise self._refuse(
                f"refused to unpickle global {module}.{name}: a dotted name is never followed"
            )
        if (module, name) not in ALLOWED:
            raise self._refuse(
                f"refused to unpickle global {module}.{name}: a file handed to clad may hold "
                "only numpy arrays and plain containers"
            )
        return ALLOWED[module, name]

    def _refuse(self, problem: str) -> InputError:
        return InputError(self._path, problem, FIELD)

    def load_build(self) -> None:
        state, inst = self.stack[-1], self.stack[-2]
        if isinstance(inst, np.ndarray) and type(inst) is np.ndarray:
            _check_array_state(state)
        elif isinstance(inst, np.dtype):
            _check_dtype_state(inst, state)
        elif not isinstance(inst, np.generic):
            raise self._refuse(f"refused BUILD (setting state) on a {type(inst).__name__}")
        super().load_build()  # type: ignore[misc]  # typeshed omits _Unpickler's load_* opcodes

    # typeshed types the dispatch table's functions as taking the C Unpickler
    dispatch[pickle.BUILD[0]] = load_build  # type: ignore[assignment]

    for _name, _code in _REFUSED_OPCODES.items():
        dispatch[_code[0]] = _refusing(_name)
    del _name, _code

    def _refuse_opcode(self, name: str) -> None:
        raise self._refuse(f"refused pickle opcode {name}: no array file needs it")


def check_plain(path: str, obj: Any, budget: int, leaves: tuple[type, ...] = ()) -> None:
    """Every node of ``obj`` is a plain value, container or numpy array (or one of ``leaves``:
    what ``feature_skim`` left unread); at most ``budget`` nodes are visited (a pickle of
    ``budget`` bytes cannot hold more distinct objects)."""
    allowed = _LEAVES + leaves
    stack, visited = [obj], 0
    while stack:
        node = stack.pop()
        visited += 1
        if visited > budget:
            raise InputError(path, "more objects than the file can hold (shared references)", FIELD)
        if type(node) is np.ndarray:
            if node.dtype.hasobject:
                stack.extend(node.ravel().tolist())
        elif isinstance(node, dict):
            stack.extend(node.keys())
            stack.extend(node.values())
        elif isinstance(node, _CONTAINERS):
            stack.extend(node)
        elif isinstance(node, type) or not isinstance(node, allowed):
            what = f"the class {node.__name__}" if isinstance(node, type) else type(node).__name__
            raise InputError(path, f"refused {what} as a value", FIELD)


def unpickle(path: str, file: Readable, size: int) -> Any:
    """The checked content of the pickle in ``file`` (``size`` bytes); one ``InputError`` for
    anything refused, truncated or malformed."""
    try:
        obj = RestrictedUnpickler(file, path).load()
    except InputError:
        raise
    except Refused as exc:
        raise InputError(path, f"refused {exc}", FIELD) from None
    except MemoryError:
        raise InputError(
            path, "pickle asks for more memory than this machine holds", FIELD
        ) from None
    except Exception as exc:  # a truncated or foreign file: many types, one line
        text = " ".join(str(exc).split())[:200]
        raise InputError(
            path, f"not a readable pickle, .npy or .npz ({type(exc).__name__}: {text})"
        ) from exc
    check_plain(path, obj, size + 16)
    return obj
