"""Experiment specs: what to train and evaluate, parsed from TOML into frozen dataclasses.

A spec names ``datasets``, a ``setting``, ``horizons``, ``training_seeds``, the evaluation
protocol (``sampling_seeds``, ``sampler``, ``checkpoint``) and ``[methods.NAME]`` tables: a
planner (``method``, default NAME) with an optional ``recipe``, ``preset`` and ``set`` overrides,
``select`` and ``gt_ends``; or a baseline (``random``, ``nearest-neighbour``), trained by nobody.
``protocol`` (the spec's, or a method's own) runs a method under a named protocol
(``clad.protocols``; ``own``: each method under the protocol named after it), which fixes its
curation, setting, selection, ends and sampling seeds.
``store = "simulate"`` builds the simulated default (what ``demo`` does), its size set by an
optional ``[simulate]`` table (``tasks``, ``videos_per_task``, ``dim``); any other spec takes
``--store``. Shipped specs live in ``specs/`` (``clad-exp run demo``).
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

from clad.config import DEVICES, SELECTS, ConfigError, SamplerSpec
from clad.evaluation.evaluate import BASELINES
from clad.planners import check_method
from schemas.layout import HORIZONS, SETTINGS, horizon_message

# a spec's, a method's and a dataset's names become directory names under --out: plain ones
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
SIMULATE = "simulate"
CHECKPOINTS = ("best", "last")


@dataclass(frozen=True)
class MethodSpec:
    """One row of the tables: a planner with its settings, or a baseline."""

    name: str  # the row's key in the spec (``clad-visual``)
    method: str  # a planner of clad.planners, or one of clad.evaluation.evaluate.BASELINES
    recipe: str | None = None  # None: the method's recipe for the dataset (clad.recipes)
    preset: str | None = None
    overrides: tuple[str, ...] = ()  # --set KEY=VALUE, after the recipe
    select: str = "val"  # checkpoint selection (train.select)
    gt_ends: bool = True  # the paper's protocol: baselines get the GT first and last actions
    datasets: tuple[str, ...] = ()  # only these of the spec's datasets; () for all
    protocol: str | None = None  # clad.protocols name or "own"; None: the spec's

    @property
    def is_baseline(self) -> bool:
        return self.method in BASELINES


@dataclass(frozen=True)
class WorldSpec:
    """The simulated world of a ``store = "simulate"`` spec (its ``[simulate]`` table); a field
    left None is the simulator's default (``pipeline.simulate.SimulateConfig``)."""

    tasks: int | None = None  # tasks C
    videos_per_task: int | None = None
    dim: int | None = None  # feature and text dimension

    def settings(self) -> dict[str, int]:
        """The fields the spec sets, as ``SimulateConfig`` keywords."""
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    datasets: tuple[str, ...]
    horizons: tuple[int, ...]
    methods: tuple[MethodSpec, ...]
    setting: str = "kepp"
    store: str | None = None  # "simulate": build the simulated default; None: --store
    world: WorldSpec = field(default_factory=WorldSpec)  # its size, for store = "simulate"
    training_seeds: tuple[int, ...] = (0,)
    sampling_seeds: int = 5
    sampler: str = "ddim:10"
    checkpoint: str = "best"  # best.pt (falls back to last.pt) or last.pt
    device: str = "auto"
    about: str = ""
    protocol: str | None = None  # every method's protocol unless it names its own

    @property
    def simulated(self) -> bool:
        return self.store == "simulate"

    def protocol_of(self, method: MethodSpec) -> str | None:
        """The protocol ``method`` runs under (``own`` resolved), or None for the spec's plain
        settings; an untrained baseline follows the protocol of the spec."""
        name = method.protocol or self.protocol
        if name == OWN:
            from clad.protocols import protocol_names

            return method.method if method.method in protocol_names() else None
        return name


SPEC_KEYS = {
    "name", "about", "datasets", "horizons", "methods", "setting", "store", "training_seeds",
    "sampling_seeds", "sampler", "checkpoint", "device", "simulate", "protocol",
}  # fmt: skip
METHOD_KEYS = {"method", "recipe", "preset", "set", "select", "gt_ends", "datasets", "protocol"}
OWN = "own"  # protocol = "own": each method under its own published protocol


def spec_names() -> list[str]:
    files = resources.files(__package__).joinpath("specs")
    return sorted(e.name.removesuffix(".toml") for e in files.iterdir() if e.name.endswith(".toml"))


def load_spec(name_or_file: str) -> ExperimentSpec:
    """A shipped spec by name (``demo``, ``paper-crosstask``) or a spec file by path."""
    shipped = resources.files(__package__).joinpath("specs", f"{name_or_file}.toml")
    if NAME.fullmatch(name_or_file) and shipped.is_file():  # a plain name: never ../
        return parse_spec(shipped.read_text(), name_or_file)
    path = Path(name_or_file)
    if not path.is_file():
        raise ConfigError(f"spec: no file {name_or_file!r} (shipped: {', '.join(spec_names())})")
    return parse_spec(path.read_text(), str(path))


def parse_spec(text: str, where: str) -> ExperimentSpec:
    """Parse and check a whole spec before any work; every problem is one line naming
    ``where`` and the key. Names are plain (they name directories under ``--out``), no list
    repeats a value, and every value has its exact type (``gt_ends = "no"`` is an error)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"spec {where}: {exc}") from exc
    check = _Checker(where)
    unknown = set(data) - SPEC_KEYS
    if unknown:
        raise ConfigError(f"spec {where}: unknown key {sorted(unknown)[0]!r}")
    methods_table = data.get("methods", {})
    if not isinstance(methods_table, dict):
        raise ConfigError(f"spec {where}: methods: a table of [methods.NAME] tables")
    if not methods_table or not data.get("datasets") or not data.get("horizons"):
        raise ConfigError(f"spec {where}: needs datasets, horizons and [methods.NAME] tables")
    datasets = check.names(data["datasets"], "datasets")
    methods = tuple(_method(name, table, check, datasets) for name, table in methods_table.items())
    fields = _spec_fields(data, check)
    world = _world(data, where)
    name = check.name(data.get("name", Path(where).stem), "name")
    return ExperimentSpec(
        name=name, datasets=datasets, methods=methods, world=world, **fields
    )  # fmt: skip


def _spec_fields(data: dict[str, Any], check: _Checker) -> dict[str, Any]:
    """The spec's scalar and list fields present in ``data``, each of its exact type."""
    fields: dict[str, Any] = {"horizons": check.horizons(data["horizons"])}
    if "training_seeds" in data:
        fields["training_seeds"] = check.integers(data["training_seeds"], "training_seeds", 0)
    if "sampling_seeds" in data:
        fields["sampling_seeds"] = check.integer(data["sampling_seeds"], "sampling_seeds", 1)
    if "sampler" in data:
        fields["sampler"] = check.text(data["sampler"], "sampler")
        try:
            SamplerSpec.parse(fields["sampler"])
        except ValueError as exc:
            raise ConfigError(f"spec {check.where}: {exc}") from exc
    choices = {"setting": SETTINGS, "checkpoint": CHECKPOINTS, "device": DEVICES}
    for key, allowed in {**choices, "store": (SIMULATE,), "about": None}.items():
        if key in data:
            fields[key] = check.text(data[key], key, allowed)
    if "protocol" in data:
        fields["protocol"] = _protocol(data["protocol"], check, "protocol")
    return fields


class _Checker:
    """Exact-type checks of one spec's values; each failure one line naming the key."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, key: str, problem: str) -> NoReturn:
        raise ConfigError(f"spec {self.where}: {key}: {problem}")

    def text(self, value: Any, key: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str):
            self.fail(key, f"a string, got {value!r}")
        if choices is not None and value not in choices:
            self.fail(key, f"{value!r} not one of {', '.join(choices)}")
        return value

    def name(self, value: Any, key: str) -> str:
        """A plain name: it becomes part of a directory name under --out."""
        if not isinstance(value, str) or not NAME.fullmatch(value):
            self.fail(key, f"{value!r} is not a plain name (letters, digits, '-' and '_', at "
                           "most 64; no path separators or '..')")  # fmt: skip
        return value

    def integer(self, value: Any, key: str, low: int) -> int:
        if type(value) is not int or value < low:  # type(): a bool is an int to isinstance
            self.fail(key, f"an integer >= {low}, got {value!r}")
        return value

    def flag(self, value: Any, key: str) -> bool:
        if type(value) is not bool:
            self.fail(key, f"true or false, got {value!r}")
        return value

    def unique(self, value: Any, key: str, item: Callable[[Any, str], Any]) -> tuple[Any, ...]:
        """A list of unique items, each checked by ``item(value, key)``."""
        if not isinstance(value, list):
            self.fail(key, f"a list, got {value!r}")
        items = tuple(item(v, f"{key}[{i}]") for i, v in enumerate(value))
        seen: set[Any] = set()
        for v in items:
            if v in seen:
                self.fail(key, f"{v!r} listed twice")
            seen.add(v)
        return items

    def names(self, value: Any, key: str) -> tuple[str, ...]:
        return self.unique(value, key, self.name)

    def integers(self, value: Any, key: str, low: int) -> tuple[int, ...]:
        return self.unique(value, key, lambda v, k: self.integer(v, k, low))

    def horizons(self, value: Any) -> tuple[int, ...]:
        def horizon(v: Any, key: str) -> int:
            if type(v) is not int or v not in HORIZONS:
                self.fail(key, horizon_message(v) if type(v) is int else f"an integer T, got {v!r}")
            return v

        return self.unique(value, "horizons", horizon)


def _world(data: dict[str, Any], where: str) -> WorldSpec:
    """The ``[simulate]`` table: only on a simulate spec, only WorldSpec's keys, integers the
    simulator accepts."""
    table = data.get("simulate", {})
    if not table:
        return WorldSpec()
    if data.get("store") != "simulate" or not isinstance(table, dict):
        raise ConfigError(f"spec {where}: simulate: a table, only with store = 'simulate'")
    known = WorldSpec.__dataclass_fields__
    for key, value in table.items():
        if key not in known:
            raise ConfigError(
                f"spec {where}: simulate: unknown key {key!r} (known: {', '.join(known)})"
            )
        if type(value) is not int:
            raise ConfigError(f"spec {where}: simulate.{key}: an integer, got {value!r}")
    world = WorldSpec(**table)
    from clad.demo import simulate_config

    try:
        simulate_config(Path("-"), world.settings())
    except ValueError as exc:
        raise ConfigError(f"spec {where}: simulate.{exc}") from exc
    return world


def _check_protocol(name: Any, where: str) -> None:
    from clad.protocols import protocol_names

    known = [*protocol_names(), OWN]
    if name is not None and name not in known:
        raise ConfigError(f"{where}: unknown {name!r} (known: {', '.join(known)})")


def _method(name: str, table: Any, check: _Checker, datasets: tuple[str, ...]) -> MethodSpec:
    key = f"methods.{name}"
    check.name(name, "methods")
    if not isinstance(table, dict):
        check.fail(key, "a table")
    unknown = set(table) - METHOD_KEYS
    if unknown:
        raise ConfigError(f"spec {check.where}: {key}: unknown key {sorted(unknown)[0]!r}")
    method = check.text(table.get("method", name), f"{key}.method")
    if method not in BASELINES:
        try:
            check_method(method)
        except ConfigError as exc:
            check.fail(f"{key}.method", str(exc))
    optional = {k: check.text(table[k], f"{key}.{k}") for k in ("recipe", "preset") if k in table}
    only = check.names(table.get("datasets", []), f"{key}.datasets")
    for dataset in only:
        if dataset not in datasets:
            check.fail(f"{key}.datasets", f"{dataset!r} is not one of the spec's datasets")
    return MethodSpec(
        name=name,
        method=method,
        overrides=check.unique(table.get("set", []), f"{key}.set", check.text),
        select=check.text(table.get("select", "val"), f"{key}.select", SELECTS),
        gt_ends=check.flag(table.get("gt_ends", True), f"{key}.gt_ends"),
        datasets=only,
        protocol=_protocol(table.get("protocol"), check, f"{key}.protocol"),
        **optional,
    )


def _protocol(name: Any, check: _Checker, key: str) -> str | None:
    """A protocol's name (``clad.protocols``, or ``own``), or None when not given."""
    if name is None:
        return None
    _check_protocol(check.text(name, key), f"spec {check.where}: {key}")
    return str(name)
