"""``clad-demo``: the whole job on the simulated default dataset, the demo specs of ``clad-exp``."""

from __future__ import annotations

from pathlib import Path

import click

from schemas.cli import CONTEXT_SETTINGS, GuardedCommand, settings


@click.command(
    cls=GuardedCommand,
    context_settings=CONTEXT_SETTINGS,
    short_help="The whole job on a simulated dataset: store, training, results.",
)
@click.version_option(package_name="clad")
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
@click.option(
    "--seeds",
    type=click.IntRange(1),
    default=None,
    help="Sampling seeds of the evaluation [default: the spec's, 3].",
)
def demo(out: Path, quick: bool, seeds: int | None) -> None:
    """Simulate a dataset, build its store, train CLAD and PDPP, evaluate against baselines:
    clad-exp run demo-quick (--quick) or clad-exp run demo, into OUT.

    Writes OUT/store (the simulated release and its store), OUT/cells (each method's run and
    evaluation) and OUT/tables.md, tables.json and plots/. A re-run resumes. Numbers on the
    simulated data are not comparable with the paper's.

    \b
    Example:
      clad-demo --out demo
      clad-demo --quick
    """
    from clad.demo import DemoConfig, run_demo

    config = settings(DemoConfig, out=out, quick=quick, seeds=seeds)
    from clad.experiments.report import unfinished_cells

    out = run_demo(config, say=click.echo)
    click.echo((out / "tables.md").read_text())
    unfinished = unfinished_cells(out)
    if unfinished:  # the tables hold the cells that finished; the exit says the rest failed
        raise click.ClickException(f"{len(unfinished)} cells not done: {', '.join(unfinished)}")
    click.echo(f"demo done: {out}/tables.md, {out}/tables.json, {out}/plots/")
