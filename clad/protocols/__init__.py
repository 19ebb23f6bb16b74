"""Named protocols: what a method's published evaluation fixes, end to end, as data.

One TOML file each (``pdpp``, ``actiondiffusion``, ``kepp``, ``schema``: a peer's code as it
runs; ``clad-paper``: the paper's Tables I-III; ``fair``: one protocol for all). Every value
carries its source (the peer's file and line, or the paper's). A protocol decides a run's store
curation and window setting, its checkpoint selection (split, period, ties), whether the ends
are given at evaluation, the sampling seeds and the peers' metric variants to show; its
published numbers stand beside ours. docs/experiments.md#protocols.
"""

from __future__ import annotations

import functools
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from schemas.curations import CURATIONS
from schemas.errors import ConfigError

# each fixed key -> a check of its value (a one-line error names the file and the key)
SELECTS = ("val", "test-peer", "last")
TIES = ("macc", "none")
VARIANTS = ("miou_batch", "miou_schema")
PERIOD = re.compile(r"(\d+) (steps|epochs)")
PAPER = "paper"  # published = "paper": the paper's tables (clad.experiments.published)


def _check_value(key: str, value: Any) -> str | None:
    """Why ``value`` is not a valid ``key``, or None."""
    checks: dict[str, tuple[Callable[[Any], bool], str]] = {
        "curation": (
            lambda v: isinstance(v, str) and v in CURATIONS,
            f"one of {', '.join(CURATIONS)}",
        ),
        "setting": (lambda v: v in ("pdpp", "kepp", "schema"), "pdpp, kepp or schema"),
        "select": (lambda v: v in SELECTS, f"one of {', '.join(SELECTS)}"),
        "select_every": (
            lambda v: isinstance(v, str) and PERIOD.fullmatch(v) is not None,
            "'N steps' or 'N epochs'",
        ),
        "select_ties": (lambda v: v in TIES, f"one of {', '.join(TIES)}"),
        "gt_ends": (lambda v: isinstance(v, bool) or v == "both", "true, false or 'both'"),
        "sampling_seeds": (lambda v: type(v) is int and v >= 1, "an integer >= 1"),
        "metric_variants": (
            lambda v: isinstance(v, list) and all(x in VARIANTS for x in v),
            f"a list of {', '.join(VARIANTS)}",
        ),
    }
    if key not in checks:
        return f"unknown key (known: {', '.join(checks)})"
    check, expected = checks[key]
    return None if check(value) else f"expected {expected}, got {value!r}"


FIXED_KEYS = (
    "curation", "setting", "select", "select_every", "select_ties", "gt_ends", "sampling_seeds",
    "metric_variants",
)  # fmt: skip


@dataclass(frozen=True)
class Fixed:
    """One value a protocol fixes, with where it comes from."""

    value: Any
    source: str


@dataclass(frozen=True)
class Published:
    """A peer's published numbers on one dataset: T -> metric -> value, and their source."""

    source: str
    values: Mapping[int, Mapping[str, float]]


@dataclass(frozen=True)
class Protocol:
    name: str
    about: str
    fixes: Mapping[str, Fixed]
    peer: str | None = None  # owner/repo@commit of the code it follows
    method: str | None = None  # the method whose published protocol it is
    datasets: tuple[str, ...] = ()  # where its source has settings
    notes: tuple[str, ...] = ()
    published: Mapping[str, Published] = field(default_factory=dict)
    paper_published: bool = False  # the paper's tables are its published numbers
    inherit: Fixed | None = None  # keys each method takes from its own protocol
    method_fixes: Mapping[str, Mapping[str, Fixed]] = field(default_factory=dict)

    def for_method(self, method: str) -> MethodProtocol:
        """What this protocol fixes for ``method``: its own values, the keys it lets a method
        take from the method's own protocol (the paper: each baseline's code), then the values
        it sets for that method alone."""
        values = dict(self.fixes)
        if self.inherit is not None and method in protocol_names():
            own = load_protocol(method)
            values |= {k: own.fixes[k] for k in self.inherit.value if k in own.fixes}
        values |= self.method_fixes.get(method, {})
        return MethodProtocol(self, method, values)


@dataclass(frozen=True)
class MethodProtocol:
    """A protocol as it applies to one method."""

    protocol: Protocol
    method: str
    values: Mapping[str, Fixed]

    def get(self, key: str, default: Any = None) -> Any:
        fixed = self.values.get(key)
        return default if fixed is None else fixed.value

    @property
    def name(self) -> str:
        return self.protocol.name

    def store_dataset(self, dataset: str) -> str:
        """The dataset's name in the store under this protocol's curation."""
        return CURATIONS[self.get("curation", "pdpp")].store_name(dataset)

    def run_layer(self, dataset: str) -> dict[str, Any]:
        """The config tables it sets (``data`` and ``train``), as a layer of the builder."""
        data: dict[str, Any] = {"dataset": self.store_dataset(dataset)}
        if "setting" in self.values:
            data["setting"] = self.get("setting")
        train: dict[str, Any] = {}
        if "select" in self.values:
            train["select"] = self.get("select")
        if "select_ties" in self.values:
            train["select_ties"] = self.get("select_ties")
        if "select_every" in self.values:
            n, unit = select_period(self.get("select_every"))
            train |= {"eval_every": n, "eval_every_epochs": 0} if unit == "steps" else {}
            train |= {"eval_every_epochs": n} if unit == "epochs" else {}
        return {"data": data, "train": train} if train else {"data": data}

    def sources(self) -> dict[str, str]:
        """The config's dotted keys this protocol sets -> the source of each."""
        keys = {
            "curation": ["data.dataset"], "setting": ["data.setting"], "select": ["train.select"],
            "select_ties": ["train.select_ties"],
            "select_every": ["train.eval_every", "train.eval_every_epochs"],
        }  # fmt: skip
        return {
            dotted: self.values[key].source
            for key, dotted_keys in keys.items()
            if key in self.values
            for dotted in dotted_keys
        }

    def published(self, dataset: str) -> Published | None:
        return self.protocol.published.get(dataset)


def select_period(text: str) -> tuple[int, str]:
    """``"1000 steps"`` -> (1000, "steps"); ``"1 epochs"`` -> (1, "epochs")."""
    match = PERIOD.fullmatch(text)
    if match is None:
        raise ConfigError(f"select_every: expected 'N steps' or 'N epochs', got {text!r}")
    return int(match.group(1)), match.group(2)


def epoch_steps(n_windows: int, batch_size: int) -> int:
    """Steps of one epoch of ``n_windows`` at ``batch_size`` (the last batch kept, as SCHEMA)."""
    return max(1, math.ceil(n_windows / batch_size))


def protocol_names() -> list[str]:
    files = resources.files(__package__)
    return sorted(e.name.removesuffix(".toml") for e in files.iterdir() if e.name.endswith(".toml"))


@functools.cache
def load_protocol(name: str) -> Protocol:
    """A shipped protocol by name; an unknown name lists the known. Read once per process:
    expanding a grid asks for it per cell, a report per row."""
    file = resources.files(__package__).joinpath(f"{name}.toml")
    if not file.is_file():
        raise ConfigError(f"protocol: unknown {name!r} (known: {', '.join(protocol_names())})")
    return parse_protocol(file.read_text(), name)


def parse_protocol(text: str, name: str) -> Protocol:
    where = f"protocol {name}"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    known = {"about", "peer", "method", "datasets", "notes", "published", "inherit", "fixes"}
    unknown = set(data) - known - {"methods"}
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r}")
    methods = data.get("methods", {})
    published = data.get("published", {})
    return Protocol(
        name=name,
        about=str(data.get("about", "")),
        fixes=_fixes(data.get("fixes", {}), f"{where}: fixes"),
        peer=data.get("peer"),
        method=data.get("method"),
        datasets=tuple(data.get("datasets", ())),
        notes=tuple(data.get("notes", ())),
        published={} if published == PAPER else _published(published, where),
        paper_published=published == PAPER,
        inherit=_inherit(data.get("inherit"), where),
        method_fixes={
            m: _fixes(t.get("fixes", {}), f"{where}: methods.{m}.fixes") for m, t in methods.items()
        },  # fmt: skip
    )


def _fixes(table: Mapping[str, Any], where: str) -> dict[str, Fixed]:
    fixes = {}
    for key, entry in table.items():
        if not isinstance(entry, dict) or set(entry) != {"value", "source"}:
            raise ConfigError(f"{where}.{key}: expected {{ value = ..., source = '...' }}")
        problem = _check_value(key, entry["value"])
        if problem:
            raise ConfigError(f"{where}.{key}: {problem}")
        fixes[key] = Fixed(entry["value"], str(entry["source"]))
    return fixes


def _inherit(entry: Any, where: str) -> Fixed | None:
    if entry is None:
        return None
    if not isinstance(entry, dict) or set(entry) != {"value", "source"}:
        raise ConfigError(f"{where}: inherit: expected {{ value = [...], source = '...' }}")
    bad = [k for k in entry["value"] if k not in FIXED_KEYS]
    if bad:
        raise ConfigError(f"{where}: inherit: unknown key {bad[0]!r}")
    return Fixed(tuple(entry["value"]), str(entry["source"]))


def _published(table: Mapping[str, Any], where: str) -> dict[str, Published]:
    found = {}
    for dataset, entry in table.items():
        rows = {}
        for key, values in entry.items():
            if key == "source":
                continue
            if not key.isdigit() or not isinstance(values, dict):
                raise ConfigError(f"{where}: published.{dataset}.{key}: expected T = {{...}}")
            rows[int(key)] = {m: float(v) for m, v in values.items()}
        if "source" not in entry:
            raise ConfigError(f"{where}: published.{dataset}: needs its source")
        found[dataset] = Published(str(entry["source"]), rows)
    return found
