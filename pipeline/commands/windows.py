"""``clad-data windows``: slice a dataset's step lists into PDPP or KEPP windows."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.commands.common import store_option, wait_option
from schemas.cli import HorizonType, horizons_of
from schemas.layout import HORIZONS, SETTINGS


@click.command()
@click.option("--dataset", required=True, help="Dataset name in the store.")
@click.option(
    "--setting",
    type=click.Choice(SETTINGS),
    required=True,
    help="How o_s and o_g are picked: pdpp (s..s+2 / e-2..e), kepp (s-1..s+1 / e-1..e+1) "
    "or fmb (the first frame s / the last frame e, repeated).",
)
@click.option(
    "--T",
    "horizons",
    type=HorizonType(),
    multiple=True,
    required=True,
    help=f"Horizon(s): T, A-B or A,B, repeatable; supported {HORIZONS.start}..{HORIZONS.stop - 1}.",
)
@click.option(
    "--frames",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Dry run: JSON {video_id: n_frames} instead of imported features (absent = none).",
)
@click.option("--text-encoder", help="Text encoder of the materialised N_s/N_g arrays.")
@click.option("--force", is_flag=True, help="Rebuild even when the stage is up to date.")
@store_option
@wait_option
def windows(
    dataset: str,
    setting: str,
    horizons: tuple[tuple[int, ...], ...],
    frames: Path | None,
    text_encoder: str | None,
    force: bool,
    store_url: str,
    wait: float,
) -> None:
    """Build the windows of DATASET for one setting and one or more horizons.

    Writes tables/windows_<setting>_T<N>.parquet and its _drops sidecar (every video that gave
    no windows, with the reason), prints a summary per split, and, without --frames,
    materialises the window arrays; then the transitions table (as `clad-data transitions`).
    Every horizon is checked (features of the current ingest, train windows for the min-max)
    before anything is written; a failing run changes nothing.

    \b
    Example:
      clad-data windows --dataset crosstask --setting kepp --T 3-6
      clad-data windows --dataset coin --setting pdpp --T 3 --T 4 --frames n_frames.json
    """
    from pipeline.build import transitions_summary, windows_stage
    from pipeline.stages.windows import WindowsConfig
    from pipeline.store import Store

    configs = [
        WindowsConfig(dataset, setting, horizon, frames=frames, force=force)
        for horizon in horizons_of(horizons)
    ]
    done = windows_stage(Store(store_url, wait=wait), configs, text_encoder)
    for result, arrays in done.windows:
        _report(result)
        if arrays is not None:
            _report_arrays(arrays)
    state = "up to date" if done.transitions.skipped else "written"
    click.echo(f"{transitions_summary(done.transitions)} ({state})")


def _report(result) -> None:
    state = "up to date" if result.up_to_date else "written"
    click.echo(
        f"{result.table}: {result.n_windows} windows ({state}); "
        f"{result.n_clamped_ends} step ends clamped"
    )
    for split, summary in result.splits.items():
        line = (
            f"  {split}: {summary.kept} of {summary.videos} videos kept, {summary.windows} windows"
        )
        if summary.dropped:
            reasons = ", ".join(f"{r} {n}" for r, n in sorted(summary.dropped.items()))
            line += f"; dropped {summary.videos - summary.kept} ({reasons})"
        click.echo(line)
    if any(s.dropped for s in result.splits.values()):
        click.echo(f"  dropped videos are listed in {result.drops}")


def _report_arrays(done) -> None:
    state = "up to date" if done.skipped else "written"
    text = f", text {done.text_encoder} ({done.text_dim}-d)" if done.text_encoder else ""
    click.echo(f"  arrays windows/{done.name}: obs {done.obs_dim}-d{text} ({state})")
    for note in done.notes:
        click.echo(f"  note: {note}")
