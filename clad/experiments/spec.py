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

import tomllib
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from clad.config import SELECTS, ConfigError, SamplerSpec
from clad.evaluation.evaluate import BASELINES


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
    if shipped.is_file():
        return parse_spec(shipped.read_text(), name_or_file)
    path = Path(name_or_file)
    if not path.is_file():
        raise ConfigError(f"spec: no file {name_or_file!r} (shipped: {', '.join(spec_names())})")
    return parse_spec(path.read_text(), str(path))


def parse_spec(text: str, where: str) -> ExperimentSpec:
    """Parse and check a spec; every problem is one line naming ``where`` and the key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"spec {where}: {exc}") from exc
    unknown = set(data) - SPEC_KEYS
    if unknown:
        raise ConfigError(f"spec {where}: unknown key {sorted(unknown)[0]!r}")
    methods = tuple(_method(name, table, where) for name, table in data.get("methods", {}).items())
    if not methods or not data.get("datasets") or not data.get("horizons"):
        raise ConfigError(f"spec {where}: needs datasets, horizons and [methods.NAME] tables")
    try:
        SamplerSpec.parse(data.get("sampler", "ddim:10"))
    except ValueError as exc:
        raise ConfigError(f"spec {where}: {exc}") from exc
    keys = ("datasets", "horizons", "training_seeds")
    lists = {k: tuple(data[k]) for k in keys if k in data}
    scalars = {k: data[k] for k in SPEC_KEYS - set(keys) - {"methods", "simulate"} if k in data}
    world = _world(data, where)
    _check_protocol(data.get("protocol"), f"spec {where}: protocol")
    return ExperimentSpec(
        **{"name": Path(where).stem, **scalars, **lists, "methods": methods, "world": world}
    )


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


def _method(name: str, table: dict[str, Any], where: str) -> MethodSpec:
    unknown = set(table) - METHOD_KEYS
    if unknown:
        raise ConfigError(f"spec {where}: methods.{name}: unknown key {sorted(unknown)[0]!r}")
    select = table.get("select", "val")
    if select not in SELECTS:
        raise ConfigError(f"spec {where}: methods.{name}.select: {select!r} not in {SELECTS}")
    return MethodSpec(
        name=name,
        method=table.get("method", name),
        recipe=table.get("recipe"),
        preset=table.get("preset"),
        overrides=tuple(table.get("set", ())),
        select=select,
        gt_ends=bool(table.get("gt_ends", True)),
        datasets=tuple(table.get("datasets", ())),
        protocol=_checked_protocol(table.get("protocol"), f"spec {where}: methods.{name}.protocol"),
    )


def _checked_protocol(name: Any, where: str) -> str | None:
    _check_protocol(name, where)
    return name
