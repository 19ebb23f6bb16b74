"""``clad-exp``: run an experiment spec's cells, list their states, render the paper's tables,
compare two experiments."""

from __future__ import annotations

import json
from pathlib import Path

import click

from clad.evaluation.render import FORMATS, Format
from clad.experiments import MAX_CELLS
from schemas.cli import CONTEXT_SETTINGS, GuardedCommand, GuardedGroup

OUT_HELP = "Experiment directory [default: experiments/<spec name>]."


@click.group(
    cls=GuardedGroup,
    context_settings=CONTEXT_SETTINGS,
    short_help="Run a spec's cells, list their states, render and compare tables.",
)
@click.version_option(package_name="clad")
def exp() -> None:
    """Experiments from a spec: clad-exp run SPEC, clad-exp status, clad-exp report, and
    clad-exp compare A B (the metric deltas of two experiments, with their intervals).

    \b
    Example:
      clad-exp run demo                # the simulated default, CPU: CLAD, PDPP, baselines
      clad-exp run demo-quick          # its one-minute smoke run (what clad-demo --quick runs)
      clad-exp run paper-crosstask --store features.zarr --jobs 4
      clad-exp status --out experiments/demo
      clad-exp report --out experiments/demo --readme
      clad-exp compare experiments/demo experiments/demo-lr
    """


@exp.command(cls=GuardedCommand, context_settings=CONTEXT_SETTINGS)
@click.argument("spec_name", metavar="SPEC")
@click.option("--store", "store_url", default=None, help="Store (not for a simulate spec).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None, help=OUT_HELP)
@click.option("--jobs", type=click.IntRange(1), default=1, show_default=True,
              help="Cells at once (local processes, each with its share of --threads).")  # fmt: skip
@click.option("--scheduler", type=click.Choice(["local", "distributed"]), default="local",
              show_default=True, help="distributed: a dask cluster, one cell per GPU resource.")  # fmt: skip
@click.option("--address", default=None, help="The dask scheduler, tcp://HOST:PORT.")
@click.option("--threads", type=click.IntRange(0), default=0,
              help="Torch threads of all the jobs together, each job its share [default: the "
              "cores this process may use: affinity and cgroup quota].")  # fmt: skip
@click.option("--dry-run", is_flag=True,
              help="List the cells that would run, resume or are done (protocol, curation, "
              "steps, a probed time estimate on a CPU), and the grid's size; write nothing.")  # fmt: skip
@click.option("--max-cells", type=click.IntRange(1), default=MAX_CELLS, show_default=True,
              help="A larger grid is refused unless --yes.")  # fmt: skip
@click.option("--yes", is_flag=True, help="Run a grid larger than --max-cells.")
def run(
    spec_name, store_url, out_dir, jobs, scheduler, address, threads, dry_run, max_cells, yes
) -> None:
    """Train and evaluate every cell of SPEC (a shipped name or a TOML file), then report.

    The whole spec is checked first (plain names, no repeats, exact types) and the grid's size
    printed; a grid over --max-cells needs --yes. A finished cell is skipped, an interrupted one
    resumes, a changed store or recipe is a new cell; a cell another clad-exp runs is left to
    it. Writes OUT/experiment.json, OUT/cells/*, OUT/tables.{md,json}, OUT/plots/ (--dry-run:
    nothing). Exits 1 when a cell failed (or ran elsewhere), listing them.

    \b
    Example:
      clad-exp run demo
      clad-exp run demo --dry-run  # the cells it would run, resume or skip, with times
      clad-exp run ablations --store features.zarr --scheduler distributed --address tcp://h:8786
    """
    from clad.training import threads as thread_policy

    thread_policy.quiet_waits()  # inherited by the job processes, before torch loads OpenMP
    if dry_run:
        from clad.experiments.plan import plan_experiment, render_plan
        from clad.experiments.report import check_grid
        from clad.experiments.spec import load_spec

        spec = load_spec(spec_name)
        check_grid(spec, None if yes else max_cells, lambda _: None)  # a huge grid: refused now
        render_plan(plan_experiment(spec, store_url, out_dir), click.echo)
        return
    from clad.experiments.report import cell_states, run_experiment, unfinished_cells
    from clad.experiments.spec import load_spec

    spec = load_spec(spec_name)  # the whole spec checked before anything is said or done
    plan = thread_policy.share(threads, jobs)
    click.echo(plan.describe())
    limit = None if yes else max_cells
    out = run_experiment(spec, store_url, out_dir, jobs, scheduler, address, click.echo,
                         plan.threads, max_cells=limit)  # fmt: skip
    click.echo((out / "tables.md").read_text())
    click.echo(f"report: {out}/tables.md, {out}/tables.json, {out}/plots/")
    unfinished, total = unfinished_cells(out), len(cell_states(out))
    if unfinished:
        listed = ", ".join(unfinished)
        raise click.ClickException(f"{len(unfinished)} of {total} cells not done: {listed}")


@exp.command(cls=GuardedCommand, context_settings=CONTEXT_SETTINGS)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="experiments/demo",
              show_default=True, help="The experiment directory.")  # fmt: skip
def status(out_dir: str) -> None:
    """List the cells of an experiment: done, running, interrupted, failed (with the error
    line) or pending.

    \b
    Example:
      clad-exp status --out experiments/demo
    """
    from clad.experiments.report import cell_states

    for key, state in cell_states(Path(out_dir)):
        error = f": {state['error']}" if state.get("error") else ""
        click.echo(f"{state['state']:<12} {key}{error}")


@exp.command(cls=GuardedCommand, context_settings=CONTEXT_SETTINGS)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="experiments/demo",
              show_default=True, help="The experiment directory.")  # fmt: skip
@click.option("--readme", is_flag=True, help="Print the README's results section instead.")
@click.option("--json", "as_json", is_flag=True, help="Print tables.json.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="md", show_default=True,
              help="md, latex (booktabs: \\usepackage{booktabs}) or csv.")  # fmt: skip
@click.option("--intervals/--no-intervals", default=True, show_default=True,
              help="Print each mean's ± 95 % half-width.")  # fmt: skip
@click.option("--bold-best/--no-bold-best", default=None,
              help="Each column's best mean in bold [default: in latex only].")  # fmt: skip
def report(
    out_dir: str,
    readme: bool,
    as_json: bool,
    fmt: Format,
    intervals: bool,
    bold_best: bool | None,
) -> None:
    """Render OUT/tables.{md,tex,csv,json} and plots (PNG, PDF, SVG) from the finished cells,
    in the paper's layout, and print the tables in --format.

    \b
    Example:
      clad-exp report --out experiments/demo --readme
      clad-exp report --out experiments/demo --format latex > table.tex
      clad-exp report --out experiments/demo --format csv --no-intervals
    """
    from clad.experiments.report import report_experiment
    from clad.experiments.tables import render_readme, render_tables

    tables = report_experiment(Path(out_dir))
    if as_json:
        click.echo(json.dumps(tables, indent=2))
    elif readme:
        click.echo(render_readme(tables))
    else:
        click.echo(render_tables(tables, fmt=fmt, intervals=intervals, bold_best=bold_best))


@exp.command(cls=GuardedCommand, context_settings=CONTEXT_SETTINGS)
@click.argument("a", type=click.Path(exists=True))
@click.argument("b", type=click.Path(exists=True))
@click.option("--json", "as_json", is_flag=True, help="Print the comparison as JSON.")
def compare(a: str, b: str, as_json: bool) -> None:
    """Compare two experiments (or clad-eval reports) row by row: per (dataset, method, T,
    metric) both means with their 95 % intervals and B - A with its 95 % Welch interval
    (unpaired, unequal variances), then the rows that only one side has.

    A and B are experiment directories (clad-exp run --out), clad-eval output directories or
    their report.json files. A trained row's interval is over training seeds, a baseline's over
    sampling seeds, as in the report.

    \b
    Example:
      clad-exp compare eval eval/ddpm  # two clad-eval reports: the rows both have
      clad-exp compare experiments/demo experiments/demo-lr --json
    """
    from clad.experiments.compare import compare as run_compare
    from clad.experiments.compare import render_comparison

    comparison = run_compare(a, b)
    if as_json:
        click.echo(json.dumps(comparison.to_json(), indent=2))
    else:
        click.echo(render_comparison(comparison), nl=False)


if __name__ == "__main__":
    exp()
