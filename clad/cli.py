"""Entry points of ``clad-train``, ``clad-eval`` and ``clad-plan``.

Each command lives in its own module so torch loads only when a command runs.
"""

from __future__ import annotations


def train_main() -> None:
    from clad.commands.train import train

    train()


def eval_main() -> None:
    from clad.commands.evaluate import evaluate

    evaluate()


def plan_main() -> None:
    from clad.commands.plan import plan

    plan()
