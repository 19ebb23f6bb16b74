"""``clad-data fetch``: download (or take from disk), verify and unpack a dataset's archives."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from pipeline.commands.common import wait_option

DEFAULT_RAW = Path("clad-raw")


def source_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """The options ``fetch`` and ``prepare`` share (where bytes come from, how they are checked)."""
    options = [
        click.option(
            "--mirror",
            "mirrors",
            multiple=True,
            metavar="URL",
            help="Base URL tried first for every artifact (<URL>/<file>); repeatable.",
        ),
        click.option(
            "--from",
            "sources",
            multiple=True,
            type=click.Path(exists=True, path_type=Path),
            help="An archive on disk, or a directory holding archives by name; repeatable. "
            "Artifacts found there are not downloaded.",
        ),
        click.option(
            "--lock",
            type=click.Path(dir_okay=False, path_type=Path),
            help="The clad-sources.lock to verify against and record into "
            "(default: next to the downloads). Commit it to share the checksums.",
        ),
        click.option(
            "--registry",
            type=click.Path(exists=True, dir_okay=False, path_type=Path),
            help="A source registry JSON of your own (default: the packaged one).",
        ),
        click.option("--retries", default=4, show_default=True, help="Retries per URL."),
        click.option("--timeout", default=60.0, show_default=True, help="Seconds of silence."),
        click.option(
            "--deadline",
            default=86400.0,
            show_default=True,
            metavar="SECONDS",
            help="Give up an artifact's download after this long, every try included "
            "(the .part is kept: a re-run resumes).",
        ),
        click.option(
            "--min-rate",
            default=1.0,
            show_default=True,
            metavar="KB/S",
            help="Give up a try that stays slower than this for a minute, then retry (0: no minimum).",
        ),
        click.option(
            "--max-download-gb",
            default=64.0,
            show_default=True,
            help="Stop a download past this size when neither registry nor lock knows the "
            "artifact's size (otherwise that size is the cap).",
        ),
        click.option(
            "--max-extract-gb",
            default=64.0,
            show_default=True,
            help="Refuse an archive that would extract more than this.",
        ),
        click.option("--no-progress", is_flag=True, help="No progress bar."),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def fetch_settings(kw: dict[str, Any]) -> dict[str, Any]:
    """The shared options as ``FetchConfig`` / ``PrepareConfig`` keyword arguments."""
    from pipeline.fetch.download import DownloadOptions
    from pipeline.fetch.extract import Limits

    positive = ("timeout", "deadline", "max_download_gb", "max_extract_gb")
    if kw["retries"] < 0 or kw["min_rate"] < 0 or min(kw[k] for k in positive) <= 0:
        raise click.UsageError(
            "--retries and --min-rate must be >= 0; --timeout, --deadline, --max-download-gb "
            "and --max-extract-gb > 0"
        )
    download = DownloadOptions(
        retries=kw["retries"],
        timeout=kw["timeout"],
        deadline=kw["deadline"],
        min_rate=kw["min_rate"] * 1024,
        max_bytes=int(kw["max_download_gb"] * 2**30),
        progress=not kw["no_progress"],
    )
    return {
        "mirrors": tuple(kw["mirrors"]),
        "sources": tuple(kw["sources"]),
        "lock": kw["lock"],
        "registry": kw["registry"],
        "download": download,
        "limits": Limits(max_bytes=int(kw["max_extract_gb"] * 2**30)),
    }


@click.command()
@click.argument("dataset")
@click.option(
    "--to",
    type=click.Path(file_okay=False, path_type=Path),
    default=DEFAULT_RAW,
    show_default=True,
    help="Download directory: archives in downloads/, the dataset unpacked in DATASET/.",
)
@wait_option
@source_options
def fetch(dataset: str, to: Path, wait: float, **kw: Any) -> None:
    """Download DATASET's archives (crosstask, coin, niv, or s3d for the S3D weights).

    Downloads resume (HTTP range requests into <file>.part) and retry with backoff; a web page
    or another format in place of an artifact is refused, and no download grows past the size
    the lock records. Every file is checked against the sha256 in clad-sources.lock, where the
    first download records it. Archives are unpacked safely (no paths outside the target, no
    links or devices, size and compression-ratio limits), each on its own, never over another
    artifact's files. One fetch of a dataset at a time: --wait SECONDS waits for another. A
    re-run with everything in place does nothing.

    \b
    Examples:
      clad-data fetch crosstask --to clad-raw
      clad-data fetch niv --from ~/Downloads            # archives already on disk
      clad-data fetch coin --mirror https://mirror.example.org/clad
    """
    from pipeline.fetch.fetcher import FetchConfig, fetch_dataset

    config = FetchConfig(dataset, to=to, wait=wait, **fetch_settings(kw))
    result = fetch_dataset(config, say=click.echo)
    for artifact in result.artifacts:
        where = f" from {artifact.origin}" if artifact.origin else ""
        recorded = " (sha256 recorded in the lock)" if artifact.recorded else ""
        click.echo(f"{artifact.key}: {artifact.state}{where}{recorded}")
    state = "up to date" if result.up_to_date else "ready"
    click.echo(f"{dataset}: {state} in {result.root} (lock: {result.lock})")
