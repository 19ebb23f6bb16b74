"""The one way a run's config is built, in layers, with the source of every value.

Each layer goes over the last: the planner's defaults (its options, typed by the registry:
``clad.planners``), the preset's sizes, the recipe (``clad.recipes``: the method's schedule for
the dataset, or ``METHOD-default``), the ``--config`` file (TOML, or a saved ``config.json``),
the command's options (``--store``, ``--T``, ``--seed``, ...), the protocol (``clad.protocols``:
the curation, setting and selection it fixes, each with its source), then each ``--set``. A value's
source is the last layer that names it, so ``--dry-run`` can say where every key came from.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clad.config.fields import ConfigError, merge, nest, parse_override, to_dict
from clad.config.presets import CPU_PRESETS, PRESETS, preset_table
from clad.config.run import RunConfig
from clad.config.sections import StageConfig

if TYPE_CHECKING:  # clad.recipes reads clad.config's errors and presets: imported when resolving
    from clad.recipes import Recipe

Layer = tuple[str, Mapping[str, Any]]  # (its source, its tables)


@dataclass(frozen=True)
class Resolved:
    config: RunConfig
    sources: dict[str, str]  # dotted key of config.json -> "preset NAME", "recipe NAME", ...
    recipe: Recipe | None
    # dotted key -> (value, source) a protocol replaced: what the recipe or options had said
    replaced: dict[str, tuple[Any, str]] = field(default_factory=dict)


def default_config(method: str) -> RunConfig:
    """``method``'s defaults: the run sections and its own ``model`` and ``train`` options."""
    from clad.planners import option_types

    model, train = option_types(method)
    return RunConfig(method=method, model=model(), train=train())


def config_from_dict(data: Mapping[str, Any], where: str = "") -> RunConfig:
    """A saved config (``config.json``, a checkpoint's) rebuilt for its method, checked."""
    method = data.get("method", "clad")
    if not isinstance(method, str):
        raise ConfigError(f"{where}method: expected a string, got {method!r}")
    return merge(default_config(method), _as_run_then(data), where)


# defaults that have changed: a saved config without the field was run with the earlier value
# (AdamW's foreach kernels before the fused ones became the default, issue 22)
_EARLIER_DEFAULTS = {"train": {"optimizer": "foreach"}}


def _as_run_then(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """``data`` with the earlier default of each changed field it does not name."""
    filled = dict(data)
    for section, earlier in _EARLIER_DEFAULTS.items():
        table = data.get(section)
        if isinstance(table, Mapping):
            filled[section] = {**earlier, **table}
    return filled


def resolve(
    method: str | None,
    preset_name: str | None,
    recipe: str | None = None,
    config_file: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
    protocol: str | None = None,
) -> Resolved:
    """The run's config, layer by layer. ``recipe``: a name or file, ``none``, or None for the
    method's recipe for the dataset (full-size presets only: ``clad.recipes.pick_recipe``).

    The method is ``--method``, else the named recipe's, else the last the file, the options or a
    ``--set method=...`` name, else CLAD. ``--preset pdpp`` (a method's name) is ``--method pdpp``
    at the ``paper`` sizes, as before presets were sizes only.
    """
    from clad.recipes import NONE, load_recipe, pick_recipe

    preset_name, method = _preset_method(preset_name, method)
    named = load_recipe(recipe) if recipe not in (None, NONE) else None
    if named is not None and method is not None and named.method != method:
        raise ConfigError(f"recipe {named.name}: is {named.method}'s, not --method {method}'s")
    later = list(_later_layers(config_file, overrides, base))
    method = method or (named.method if named else None) or _named_method(later) or "clad"
    config = replace(
        merge(default_config(method), preset_table(preset_name), lenient=True), preset=preset_name
    )
    sources = {key: f"preset {preset_name}" for key, _ in flatten(to_dict(config))}
    data = dict((base or {}).get("data", {}))
    chosen = named or pick_recipe(recipe, method, preset_name, data.get("dataset", ""))
    layers = later
    if chosen is not None:
        recipe_layer = {**chosen.for_horizon(data.get("horizon", 3)), "recipe": chosen.name}
        layers = [(f"recipe {chosen.name}", recipe_layer), *later]
    layer_sources: dict[str, dict[str, str]] = {}
    if protocol:
        layers, layer_sources = _with_protocol(layers, protocol, method, data.get("dataset", ""))
    replaced: dict[str, tuple[Any, str]] = {}
    for source, layer in layers:
        before = dict(flatten(to_dict(config))) if source in layer_sources else {}
        config = merge(config, layer, "" if source in ("option", "--set") else f"{source}: ")
        after = dict(flatten(to_dict(config))) if before else {}
        replaced |= {
            k: (before[k], sources[k]) for k, _ in flatten(layer)
            if k in before and before[k] != after.get(k) and k != "protocol"
        }  # fmt: skip
        cited = layer_sources.get(source, {})
        sources.update((key, cited.get(key, source)) for key, _ in flatten(layer))
    if config.method != method:
        raise ConfigError(
            f"method: {config.method!r} set after the config was built for {method!r}"
        )
    if chosen is not None and chosen.method != config.method:
        raise ConfigError(f"recipe {chosen.name}: is {chosen.method}'s, not {config.method}'s")
    config = _scaled_eval_every(config, sources)
    return Resolved(config, sources, chosen, replaced)


def _with_protocol(
    layers: list[Layer], name: str, method: str, dataset: str
) -> tuple[list[Layer], dict[str, dict[str, str]]]:
    """``layers`` with the protocol's after the options and before every ``--set``; the
    source of each key it sets is the protocol's file and line."""
    from clad.protocols import load_protocol

    applied = load_protocol(name).for_method(method)
    source = f"protocol {name}"
    layer = {**applied.run_layer(dataset), "protocol": name}
    at = next((i for i, (s, _) in enumerate(layers) if s == "--set"), len(layers))
    named = {key: f"{source}: {cite}" for key, cite in applied.sources().items()}
    return [*layers[:at], (source, layer), *layers[at:]], {source: named}


EVALS_PER_STAGE = 10  # validations of a CPU preset's longest stage when eval_every is its own


def _scaled_eval_every(config: RunConfig, sources: dict[str, str]) -> RunConfig:
    """A CPU preset's ``eval_every`` (tiny: 3, small: 500) is a floor that grows with the steps:
    at most ``EVALS_PER_STAGE`` validations of the longest stage, so a 100-step tiny run
    validates 10 times, not 33. Only when nothing after the preset set it."""
    if (
        config.preset not in CPU_PRESETS
        or sources.get("train.eval_every") != f"preset {config.preset}"
    ):
        return config
    stages = [getattr(config.train, f.name) for f in dataclasses.fields(config.train)]
    longest = max((s.steps for s in stages if isinstance(s, StageConfig)), default=0)
    every = max(config.train.eval_every, longest // EVALS_PER_STAGE)
    if every == config.train.eval_every:
        return config
    sources["train.eval_every"] += f" (scaled: 1/{EVALS_PER_STAGE} of {longest} steps)"
    return replace(config, train=replace(config.train, eval_every=every))


def build_config(
    preset_name: str | None = None,
    config_file: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
    method: str | None = None,
    recipe: str | None = None,
    protocol: str | None = None,
) -> RunConfig:
    """:func:`resolve`'s config alone."""
    return resolve(method, preset_name, recipe, config_file, overrides, base, protocol).config


def flatten(data: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every leaf of nested tables: ``("train.diffusion.lr", 5e-4)``."""
    for key, value in data.items():
        if isinstance(value, Mapping):
            yield from flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _preset_method(preset_name: str | None, method: str | None) -> tuple[str, str | None]:
    """The sizes and the method asked for; a method's name as the preset asks for that method."""
    from clad.planners import PLANNERS, check_method

    if method is not None:
        check_method(method)  # an unknown --method lists the known
    if preset_name is None or preset_name in PRESETS:
        return preset_name or "paper", method
    if preset_name in PLANNERS:
        if method not in (None, preset_name):
            raise ConfigError(
                f"preset: {preset_name!r} is a method (--method {preset_name}); the presets are "
                f"sizes: {', '.join(PRESETS)}"
            )
        return "paper", preset_name
    preset_table(preset_name)  # raises, listing the presets
    raise AssertionError  # unreachable


def _later_layers(
    config_file: str | Path | None, overrides: Iterable[str], base: Mapping[str, Any] | None
) -> Iterator[Layer]:
    if config_file is not None:
        yield f"file {config_file}", read_config_file(Path(config_file))
    if base:
        yield "option", base
    for text in overrides:
        keys, value = parse_override(text)
        yield "--set", nest(keys, value)


def read_config_file(path: Path) -> dict[str, Any]:
    """A TOML file of config tables, or a run's saved ``config.json``."""
    try:
        text = path.read_text()
        if path.suffix == ".json":
            data = json.loads(text)
            if not isinstance(data, dict):
                raise ConfigError(f"{path}: expected a JSON object of config tables")
            return data
        return tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: {getattr(exc, 'strerror', None) or exc}") from exc
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def _named_method(layers: list[Layer]) -> str | None:
    named = [layer["method"] for _, layer in layers if isinstance(layer.get("method"), str)]
    if named:
        from clad.planners import check_method

        check_method(named[-1])
    return named[-1] if named else None
