"""``clad-eval``: test-split metrics of trained runs beside the baselines, per horizon."""

from __future__ import annotations

import click

from clad.config import DEVICES
from schemas.cli import CONTEXT_SETTINGS, GuardedCommand, HorizonType, horizons_of, settings
from schemas.layout import SETTINGS


@click.command(
    cls=GuardedCommand,
    context_settings=CONTEXT_SETTINGS,
    short_help="Test-split metrics of trained runs beside the baselines.",
)
@click.version_option(package_name="clad")
@click.option(
    "--run",
    "runs",
    multiple=True,
    type=click.Path(exists=True, file_okay=False),
    help="A clad-train run directory (repeatable; one model at one horizon each).",
)
@click.option("--store", "store_url", default=None, help="Store [default: the first run's].")
@click.option("--dataset", default=None, help="Dataset, for baselines without --run.")
@click.option("--setting", type=click.Choice(SETTINGS), default=None, help="For baselines only.")
@click.option(
    "--T",
    "horizons",
    type=HorizonType(),
    multiple=True,
    help="Horizons: 3, 3-4 or 3,5 (repeatable) [default: the runs'].",
)
@click.option(
    "--seeds", type=click.IntRange(1), default=5, show_default=True, help="Sampling seeds."
)
@click.option("--sampler", default="ddim:10", show_default=True, help="ddim:STEPS or ddpm (all N).")
@click.option(
    "--gt-ends/--no-gt-ends",
    default=True,
    show_default=True,
    help="Give baselines (PDPP, random, NN) the ground-truth first and last actions.",
)
@click.option(
    "--checkpoint", type=click.Choice(["best", "last"]), default="best", show_default=True
)
@click.option("--out", "out_dir", default="eval", show_default=True, help="Report directory.")
@click.option("--batch-size", type=click.IntRange(1), default=256, show_default=True)
@click.option(
    "--miou-batch-size",
    type=click.IntRange(1),
    default=256,
    show_default=True,
    help="Batch size of the peers' batch-level mIoU column.",
)
@click.option("--device", type=click.Choice(DEVICES), default="auto")
@click.option(
    "--threads",
    type=click.IntRange(0),
    default=0,
    help="Torch threads [default: the cores this process may use: affinity and cgroup quota].",
)
@click.option(
    "--peer-metrics",
    is_flag=True,
    help="Show the peers' mIoUs in report.md too: the PDPP family's batch IoU and SCHEMA's "
    "bitwise one (report.json always holds them).",
)
def evaluate(
    runs: tuple[str, ...],
    store_url: str | None,
    dataset: str | None,
    setting: str | None,
    horizons: tuple[tuple[int, ...], ...],
    seeds: int,
    sampler: str,
    gt_ends: bool,
    checkpoint: str,
    out_dir: str,
    batch_size: int,
    miou_batch_size: int,
    device: str,
    threads: int,
    peer_metrics: bool,
) -> None:
    """Evaluate runs on the test split beside random and nearest-neighbour baselines.

    Every metric (SR, mAcc, mSIoU, first/last-step accuracy; the peers' mIoUs with
    --peer-metrics) is the mean over sampling seeds with a 95 % t-interval. Baselines (PDPP, ActionDiffusion and KEPP runs,
    random, nearest neighbour) get the ground-truth first and last actions unless --no-gt-ends,
    and their rows say so; CLAD never does. Writes OUT/report.md, OUT/report.json and
    OUT/plots/ (PNG, with PDF and SVG twins).

    \b
    Example:
      clad-eval --run runs/crosstask_kepp_T3_small --run runs/crosstask_kepp_T3_small-pdpp --seeds 5
      clad-eval --run runs/crosstask_kepp_T3_small --sampler ddpm --out eval/ddpm
      clad-eval --run runs/crosstask_kepp_T3_small --peer-metrics  # + the peers' mIoUs
      clad-eval --store features.zarr --dataset crosstask --setting kepp --T 3-4  # baselines only
    """
    from clad.training import threads as thread_policy

    thread_policy.quiet_waits()  # before torch loads its OpenMP runtime
    from clad.config import SamplerSpec
    from clad.evaluation.evaluate import EvalConfig
    from clad.evaluation.evaluate import evaluate as run_evaluation
    from clad.evaluation.report import render_markdown

    config = settings(  # settings first: a bad option is a usage error before anything loads
        EvalConfig,
        runs=runs,
        store=store_url,
        dataset=dataset,
        setting=setting,
        horizons=horizons_of(horizons),
        seeds=seeds,
        sampler=settings(SamplerSpec.parse, sampler),
        checkpoint=checkpoint,  # type: ignore[arg-type]
        gt_ends=gt_ends,
        batch_size=batch_size,
        miou_batch_size=miou_batch_size,
        peer_metrics=peer_metrics,
        device=device,
        threads=thread_policy.share(threads).threads,
        out_dir=out_dir,
    )
    report = run_evaluation(config, report=lambda line: click.echo(line, err=True))
    click.echo(render_markdown(report))
    click.echo(f"report: {out_dir}/report.md, {out_dir}/report.json, {out_dir}/plots/")


if __name__ == "__main__":
    evaluate()
