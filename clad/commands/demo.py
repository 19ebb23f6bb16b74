"""``clad-demo``: the whole job on the simulated default dataset (what ``./dev.sh demo`` runs)."""

from __future__ import annotations

from pathlib import Path

import click

from schemas.cli import CONTEXT_SETTINGS, GuardedCommand


@click.command(cls=GuardedCommand, context_settings=CONTEXT_SETTINGS)
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("demo"),
    show_default=True,
    help="Directory for the release, the store and the results.",
)
@click.option(
    "--quick",
    is_flag=True,
    help="A small world and a short training: a smoke run in about a minute.",
)
@click.option("--seeds", default=3, show_default=True, help="Evaluation seeds.")
def demo(out: Path, quick: bool, seeds: int) -> None:
    """Simulate a dataset, build its store, train CLAD and PDPP, evaluate against baselines.

    Writes OUT/sim (the simulated release), OUT/features.zarr (the store), OUT/runs (CLAD and
    PDPP for T = 3 and 4) and OUT/eval (the results table and plots). A re-run resumes. Numbers on
    the simulated data are not comparable with the paper's.

    \b
    Example:
      clad-demo --out demo
      clad-demo --quick
    """
    from clad.demo import DemoConfig, run_demo

    try:
        config = DemoConfig(out=out, quick=quick, seeds=seeds)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from exc
    result = run_demo(config, say=click.echo)
    click.echo(f"\ndemo done: store {result.store}; results in {result.report}")
