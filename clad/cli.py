"""Entry points of ``clad-train``, ``clad-eval``, ``clad-plan``, ``clad-demo`` and ``clad-exp``.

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


def demo_main() -> None:
    from clad.commands.demo import demo

    demo()


def exp_main() -> None:
    from clad.commands.exp import exp

    exp()
