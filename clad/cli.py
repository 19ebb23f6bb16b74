"""``clad``: one command group (``clad train|eval|plan|exp|demo``) and its aliases.

``clad-train``, ``clad-eval``, ``clad-plan``, ``clad-exp`` and ``clad-demo`` run the same Click
commands under their own names. Each command lives in its own module of ``clad.commands``, loaded
only when it runs or its help is shown, so torch loads only when a command needs it.
"""

from __future__ import annotations

import importlib

import click

from schemas.cli import CONTEXT_SETTINGS, LazyGroup

# command name -> "module:attribute"; the aliases are clad-<name>
COMMANDS = {
    "train": "clad.commands.train:train",
    "eval": "clad.commands.evaluate:evaluate",
    "plan": "clad.commands.plan:plan",
    "exp": "clad.commands.exp:exp",
    "demo": "clad.commands.demo:demo",
}


@click.group(cls=LazyGroup, lazy_commands=COMMANDS, context_settings=CONTEXT_SETTINGS)
@click.version_option(package_name="clad")
def main() -> None:
    """Train, evaluate and run procedure planners on a clad-data store.

    Each command is also an executable of its own: clad train is clad-train, clad eval is
    clad-eval, and so on.

    \b
    A typical run:
      clad train --store features.zarr --dataset crosstask --T 3
      clad eval --run runs/crosstask_kepp_T3_paper
      clad exp run demo
    """


def _alias(name: str) -> None:
    module_name, attribute = COMMANDS[name].split(":")
    getattr(importlib.import_module(module_name), attribute)()


def train_main() -> None:
    _alias("train")


def eval_main() -> None:
    _alias("eval")


def plan_main() -> None:
    _alias("plan")


def exp_main() -> None:
    _alias("exp")


def demo_main() -> None:
    _alias("demo")
