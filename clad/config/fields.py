"""Checking and merging config tables: the one way a TOML table, a recipe or a ``--set`` reaches a
frozen config dataclass, with the dotted field named in every error."""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, Literal

from schemas.errors import ConfigError  # noqa: F401 - clad.config.ConfigError, the same class


def require(ok: bool, name: str, problem: str) -> None:
    """``name`` is the field's name in its dataclass; ``merge`` prefixes the section."""
    if not ok:
        raise ConfigError(f"{name}: {problem}")


def at_least(config: Any, low: int, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        require(value >= low, name, f"must be >= {low}, got {value!r}")


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-able dict of a config dataclass (tuples become lists)."""
    return dataclasses.asdict(config)


def merge(base: Any, data: Mapping[str, Any], where: str = "", lenient: bool = False) -> Any:
    """``base`` with ``data``'s (possibly partial) tables over it, each value checked against
    its field's type; ``where`` prefixes every error (a file's path, ``"recipe NAME: "``).
    ``lenient``: keys ``base`` has no field for are skipped (a preset's sizes of other planners)."""
    fields = {f.name: f for f in dataclasses.fields(base)}
    hints = typing.get_type_hints(type(base))
    changes = {}
    for key, value in data.items():
        name = f"{where}{key}"
        if key not in fields:
            if lenient:
                continue
            raise ConfigError(f"{name}: unknown field (one of {', '.join(fields)})")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{name}: expected a table, got {value!r}")
            changes[key] = merge(current, value, f"{name}.", lenient)
        else:
            changes[key] = _coerce(value, hints[key], name)
    try:
        return replace(base, **changes)
    except ConfigError as exc:  # from this level's __post_init__: name the section
        raise ConfigError(f"{where}{exc}") from exc
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where.rstrip('.') or 'config'}: {exc}") from exc


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """Check ``value`` against a field's type hint; ints widen to floats, lists to tuples."""
    origin = typing.get_origin(hint)
    if origin is Literal:
        if value not in typing.get_args(hint):
            raise ConfigError(f"{name}: {value!r} is not one of {typing.get_args(hint)}")
        return value
    if origin in (tuple, list) or hint in (tuple, list):
        (item,) = typing.get_args(hint)[:1] or (Any,)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name}: expected a list, got {value!r}")
        return tuple(_coerce(v, item, name) for v in value)
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{name}: union-typed fields are not supported")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint is Any or (isinstance(value, hint) and not (hint is int and isinstance(value, bool))):
        return value
    raise ConfigError(f"{name}: expected {hint.__name__}, got {value!r}")


def parse_override(text: str) -> tuple[list[str], Any]:
    """``train.diffusion.steps=500`` -> (["train", "diffusion", "steps"], 500).

    The value is read as TOML (numbers, booleans, lists, quoted strings); a bare word is a string.
    """
    if "=" not in text:
        raise ConfigError(f"--set {text}: expected key=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip().split("."), value


def nest(path: list[str], value: Any) -> dict[str, Any]:
    """``(["a", "b"], 1)`` -> ``{"a": {"b": 1}}``."""
    out: Any = value
    for key in reversed(path):
        out = {key: out}
    return out
