"""The planners by name: ``clad-train --method NAME`` builds one, checkpoints record the name.

A planner is a folder ``clad/planners/<name>/`` with ``planner.py`` (a class following
:class:`clad.planners.base.Planner`) and ``options.py`` (its ``Model`` and ``Train`` option
dataclasses, torch-free); adding one is that folder, a line in ``PLANNERS`` and its recipes
(docs/adding-a-planner.md). Entries are import paths, so listing the names (the CLI's
``--method`` choices) or typing a config imports no torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from clad.config.fields import ConfigError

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
    """Add a planner ``package.module:Class`` under ``name`` (a later planner, or a test's);
    its options are ``Model`` and ``Train`` of the ``options`` module beside that module."""
    PLANNERS[name] = target


def _target(method: str) -> tuple[str, str]:
    if method not in PLANNERS:
        raise ConfigError(f"method: unknown {method!r} (one of {', '.join(PLANNERS)})")
    module, _, name = PLANNERS[method].partition(":")
    return module, name


def check_method(method: str) -> None:
    """An unknown name is a ``ConfigError`` listing the known; imports nothing."""
    _target(method)


def planner_class(method: str) -> type[Planner]:
    """The planner class of ``method``; an unknown name is a ``ConfigError`` listing the known."""
    module, name = _target(method)
    cls: type[Planner] = getattr(importlib.import_module(module), name)
    return cls


def option_types(method: str) -> tuple[type, type]:
    """``method``'s ``(Model, Train)`` option dataclasses, from ``options.py`` beside its planner."""
    module, _ = _target(method)
    options = importlib.import_module(f"{module.rpartition('.')[0]}.options")
    return options.Model, options.Train
