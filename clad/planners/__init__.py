"""The planners by name: ``clad-train --method NAME`` builds one, checkpoints record the name.

A planner is a folder ``clad/planners/<name>/`` with ``planner.py`` (a class following
:class:`clad.planners.base.Planner`) and ``options.py`` (its ``Model`` and ``Train`` option
dataclasses, torch-free); adding one is that folder, a line in ``PLANNERS`` and its recipes
(docs/adding-a-planner.md). A planner of another package needs no edit here: its package
declares it in the ``clad.planners`` entry-point group (``NAME = "package.module:Class"``), or
``--method package.module:Class`` names it directly; either way its options are the ``options``
module beside that module, and ``config.json`` records the name as given. Entries are import
paths, so listing the names (the CLI's ``--method`` choices) or typing a config imports no torch.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import re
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


ENTRY_POINTS = "clad.planners"  # the entry-point group installed packages declare planners in
# --method package.module:Class, a planner named by where it lives
IMPORT_PATH = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+:[A-Za-z_]\w*")


def register(name: str, target: str) -> None:
    """Add a planner ``package.module:Class`` under ``name`` (a later planner, or a test's);
    its options are ``Model`` and ``Train`` of the ``options`` module beside that module."""
    PLANNERS[name] = target


def methods() -> dict[str, str]:
    """Every planner by name: the built-in and registered ones, then the installed packages'
    ``clad.planners`` entry points (a built-in name is never shadowed). Imports no planner."""
    installed = importlib.metadata.entry_points(group=ENTRY_POINTS)
    return {**PLANNERS, **{ep.name: ep.value for ep in installed if ep.name not in PLANNERS}}


def _target(method: str) -> tuple[str, str]:
    known = methods()
    target = known.get(method) or (method if IMPORT_PATH.fullmatch(method) else None)
    if target is None:
        raise ConfigError(
            f"method: unknown {method!r} (one of {', '.join(known)}, or package.module:Class)"
        )
    module, _, name = target.partition(":")
    return module, name


def _import(method: str, module: str) -> object:
    """``module``, or a ``ConfigError`` naming the method when it does not import."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(f"method {method}: cannot import {module} ({exc})") from exc


def check_method(method: str) -> None:
    """An unknown name is a ``ConfigError`` listing the known; imports nothing."""
    _target(method)


def planner_class(method: str) -> type[Planner]:
    """The planner class of ``method``; an unknown name is a ``ConfigError`` listing the known."""
    from clad.planners.base import Planner

    module, name = _target(method)
    cls = getattr(_import(method, module), name, None)
    if not (isinstance(cls, type) and issubclass(cls, Planner)):
        raise ConfigError(f"method {method}: {module}.{name} is not a clad.planners.base.Planner")
    return cls


def option_types(method: str) -> tuple[type, type]:
    """``method``'s ``(Model, Train)`` option dataclasses, from ``options.py`` beside its planner
    (torch-free: typing a config imports no network)."""
    from clad.config.run import TrainConfig

    module, _ = _target(method)
    package = module.rpartition(".")[0]
    options = _import(method, f"{package}.options")
    model, train = getattr(options, "Model", None), getattr(options, "Train", None)
    if not (isinstance(model, type) and dataclasses.is_dataclass(model)) or not (
        isinstance(train, type)
        and issubclass(train, TrainConfig)
        and dataclasses.is_dataclass(train)
    ):
        raise ConfigError(
            f"method {method}: {package}.options needs dataclasses Model and Train "
            "(a clad.config.TrainConfig subclass): docs/adding-a-planner.md"
        )
    return model, train
