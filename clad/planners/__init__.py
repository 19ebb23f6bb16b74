"""The planners by name: ``clad-train --method NAME`` builds one, checkpoints record the name.

A planner is one module with a class that follows :class:`clad.planners.base.Planner`; adding one
is that file, a line in ``PLANNERS`` and its presets (``clad.config``). Entries are import paths,
so listing the names (the CLI's ``--method`` choices) imports no torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clad.config import ConfigError, RunConfig, build_config

if TYPE_CHECKING:
    from clad.planners.base import Planner

PLANNERS: dict[str, str] = {
    "clad": "clad.planners.clad.planner:CladPlanner",
    "pdpp": "clad.planners.pdpp.planner:PdppPlanner",
    "actiondiffusion": "clad.planners.actiondiffusion.planner:ActionDiffusionPlanner",
    "kepp": "clad.planners.kepp.planner:KeppPlanner",
    "schema": "clad.planners.schema.planner:SchemaPlanner",
}


def register(name: str, target: str) -> None:
    """Add a planner ``module:Class`` under ``name`` (a later planner, or a test's)."""
    PLANNERS[name] = target


def planner_class(method: str) -> type[Planner]:
    """The planner class of ``method``; an unknown name is a ``ConfigError`` listing the known."""
    if method not in PLANNERS:
        raise ConfigError(f"method: unknown {method!r} (one of {', '.join(PLANNERS)})")
    module, _, name = PLANNERS[method].partition(":")
    cls: type[Planner] = getattr(importlib.import_module(module), name)
    return cls


def run_config(
    method: str | None,
    preset_name: str | None,
    config_file: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
) -> RunConfig:
    """clad-train's config: ``--method`` picks the planner, ``--preset`` the sizes.

    Either alone implies the other: a method's ``default_preset`` (pdpp: ``pdpp``, PDPP's
    paper sizes; else ``paper``), a preset's method (``pdpp``: PDPP; else CLAD). A method
    named in the file or by ``--set method=...`` must be registered too.
    """
    if preset_name is None:
        preset_name = planner_class(method).default_preset if method else "paper"
    config = build_config(preset_name, config_file, overrides, base, method=method)
    planner_class(config.method)
    return config
