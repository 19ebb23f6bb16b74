"""Recipes: the training settings of a method's own code for one dataset, as data.

One TOML file per (method, dataset), ``METHOD-DATASET.toml`` (and ``METHOD-default.toml``), with
a ``[recipe]``, a ``[config]`` and optional ``[horizons.T]`` tables; a recipe may ``extends``
another. Details: docs/recipes.md §1.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from clad.config.fields import ConfigError
from clad.config.presets import CPU_PRESETS

NONE = "none"  # --recipe none: the preset alone, whatever the preset


@dataclass(frozen=True)
class Recipe:
    """One recipe file, parsed; its config tables are checked when they are applied."""

    name: str  # METHOD-DATASET for a shipped recipe, the path for a file
    method: str
    dataset: str
    sources: tuple[str, ...]  # where its values come from (repository:path:lines)
    notes: tuple[str, ...]  # what it chooses where the sources say nothing, and why
    config: Mapping[str, Any]  # tables as in config.json
    horizons: Mapping[int, Mapping[str, Any]] = field(default_factory=dict)
    extends: str = ""  # the recipe its tables go over ("" once resolved by load_recipe)

    def for_horizon(self, horizon: int) -> dict[str, Any]:
        """The config tables at ``horizon``: ``[config]`` with ``[horizons.T]`` over it."""
        return deep_merge(self.config, self.horizons.get(horizon, {}))

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "method": self.method,
            "dataset": self.dataset,
            "sources": list(self.sources),
            "notes": list(self.notes),
            "config": dict(self.config),
            "horizons": {str(t): dict(v) for t, v in self.horizons.items()},
        }


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over``'s values in place of its own, tables merged key by key."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _shipped() -> dict[str, Any]:
    return {
        entry.name.removesuffix(".toml"): entry
        for entry in resources.files(__name__).iterdir()
        if entry.name.endswith(".toml")
    }


def load_recipe(name_or_file: str) -> Recipe:
    """A shipped recipe by name, or a recipe file by path; unknown names list the known."""
    shipped = _shipped()
    if name_or_file in shipped:
        return _extended(parse_recipe(shipped[name_or_file].read_text(), name_or_file))
    path = Path(name_or_file)
    if path.suffix == ".toml" or path.is_file():
        try:
            return _extended(parse_recipe(path.read_text(), str(path)))
        except OSError as exc:
            raise ConfigError(f"recipe {path}: {exc.strerror or exc}") from exc
    raise ConfigError(
        f"recipe: unknown {name_or_file!r} (a file, {NONE}, or one of {', '.join(shipped)})"
    )


def parse_recipe(text: str, name: str) -> Recipe:
    """Parse a recipe file's text; a wrong table or field is one line naming ``name``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"recipe {name}: {exc}") from exc
    unknown = set(data) - {"recipe", "config", "horizons"}
    extends = data.get("recipe", {}).get("extends", "")
    if not isinstance(extends, str):
        raise ConfigError(f"recipe {name}: recipe.extends must be a recipe's name")
    if unknown:
        raise ConfigError(f"recipe {name}: unknown table {sorted(unknown)[0]!r}")
    head = data.get("recipe", {})
    for key in ("method", "dataset"):
        if not isinstance(head.get(key), str) or not head[key]:
            raise ConfigError(f"recipe {name}: recipe.{key} must be a non-empty string")
    horizons = {}
    for key, value in data.get("horizons", {}).items():
        if not key.isdigit() or not isinstance(value, dict):
            raise ConfigError(f"recipe {name}: horizons.{key} must be a table named by a T")
        horizons[int(key)] = value
    return Recipe(
        name=name,
        method=head["method"],
        dataset=head["dataset"],
        sources=tuple(head.get("sources", ())),
        notes=tuple(head.get("notes", ())),
        config=data.get("config", {}),
        horizons=horizons,
        extends=extends,
    )


def _extended(recipe: Recipe, seen: tuple[str, ...] = ()) -> Recipe:
    """``recipe`` over the recipe it extends (and so on), as one recipe under its own name."""
    if not recipe.extends:
        return recipe
    if recipe.extends in (*seen, recipe.name):
        raise ConfigError(f"recipe {recipe.name}: extends itself through {recipe.extends!r}")
    shipped = _shipped()
    if recipe.extends not in shipped:
        raise ConfigError(f"recipe {recipe.name}: extends unknown {recipe.extends!r}")
    text = shipped[recipe.extends].read_text()
    base = _extended(parse_recipe(text, recipe.extends), (*seen, recipe.name))
    horizons = {t: deep_merge(base.horizons.get(t, {}), recipe.horizons.get(t, {}))
                for t in {*base.horizons, *recipe.horizons}}  # fmt: skip
    return Recipe(
        name=recipe.name,
        method=recipe.method,
        dataset=recipe.dataset,
        sources=(*base.sources, *recipe.sources),
        notes=(*recipe.notes, *base.notes),
        config=deep_merge(base.config, recipe.config),
        horizons=horizons,
    )


def pick_recipe(asked: str | None, method: str, preset: str, dataset: str) -> Recipe | None:
    """The recipe a run takes: the one ``asked`` for (a name or a file; ``none``: no recipe),
    else, for a full-size preset, ``METHOD-DATASET`` or ``METHOD-default`` when shipped."""
    if asked == NONE:
        return None
    if asked is not None:
        return load_recipe(asked)
    if preset in CPU_PRESETS:
        return None
    shipped = _shipped()
    for name in (f"{method}-{dataset}", f"{method}-default"):
        if name in shipped:
            return load_recipe(name)
    return None
