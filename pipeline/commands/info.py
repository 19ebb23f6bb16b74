"""``clad-data info``: a readable summary of a store."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import click

from pipeline.commands.common import store_option, user_errors


@dataclass(frozen=True)
class TableSummary:
    name: str
    rows: int
    schema_version: str
    stage: str | None  # the manifest stage that lists it among its outputs; None: uncommitted


@dataclass(frozen=True)
class StageSummary:
    stage: str
    time: str
    params: Mapping[str, Any]
    inputs: str  # e.g. "annotations/ (2750 files), tasks_primary.txt"


@dataclass(frozen=True)
class DatasetSummary:
    name: str
    tables: tuple[TableSummary, ...]
    splits: Mapping[str, int]  # split -> videos
    video_meta: Mapping[str, str]  # the videos table's clad.* metadata
    stages: tuple[StageSummary, ...]


def summarize(store) -> list[DatasetSummary]:
    """Every dataset of ``store``: tables, splits and the stages that wrote them."""
    from schemas import StoreError

    names = store.datasets()
    if not names:
        raise StoreError(store.url, "no datasets here: run clad-data ingest first")
    return [_summarize_dataset(store, name) for name in names]


def _summarize_dataset(store, dataset: str) -> DatasetSummary:
    import pyarrow.parquet as pq

    from schemas import layout

    manifest = store.manifest(dataset)
    folder = store.path(dataset, layout.TABLES_DIR)
    files = store.fs.ls(folder, detail=False) if store.fs.exists(folder) else []
    names = sorted(
        f.rsplit("/", 1)[-1].removesuffix(".parquet") for f in files if f.endswith(".parquet")
    )
    tables = []
    for name in names:
        meta = store.table_metadata(dataset, name)
        rows = pq.read_metadata(store.table_path(dataset, name), filesystem=store.fs).num_rows
        tables.append(
            TableSummary(name, rows, meta.get("schema_version", "?"), _writer(manifest, name))
        )
    splits, video_meta = {}, {}
    if "videos" in names:
        videos = store.read_table(dataset, "videos", validate=False)
        splits = dict(Counter(videos.column("split").to_pylist()).most_common())
        video_meta = store.table_metadata(dataset, "videos")
    stages = tuple(
        StageSummary(
            stage, rec.get("time", "?"), rec.get("params", {}), _inputs(rec.get("inputs", {}))
        )
        for stage, rec in manifest.items()
    )
    return DatasetSummary(dataset, tuple(tables), splits, video_meta, stages)


def _writer(manifest: Mapping[str, Any], table: str) -> str | None:
    for stage, record in manifest.items():
        for output in record.get("outputs", []):
            if output.rsplit("/", 1)[-1].removesuffix(".parquet") == table:
                return stage
    return None


def _inputs(inputs: Mapping[str, str], shown: int = 4) -> str:
    """Input files grouped by their top folder: ``annotations/ (2750 files), videos_val.csv``."""
    groups = Counter(key.split("/", 1)[0] + "/" if "/" in key else key for key in inputs)
    parts = [f"{name} ({n} files)" if n > 1 else name for name, n in groups.items()]
    more = f", ... ({len(parts) - shown} more)" if len(parts) > shown else ""
    return (", ".join(parts[:shown]) + more) or "none"


def render(store_url: str, datasets: list[DatasetSummary]) -> list[str]:
    """The lines ``info`` prints."""
    lines = [f"store {store_url}: {len(datasets)} dataset(s)"]
    for ds in datasets:
        lines.append(f"\n{ds.name}")
        if ds.splits:
            lines.append("  splits: " + ", ".join(f"{s} {n}" for s, n in ds.splits.items()))
        for key in ("drop_rule", "ingest_notes"):
            if key in ds.video_meta:
                value = ds.video_meta[key]
                if key == "ingest_notes":
                    value = "; ".join(json.loads(value)) or "none"
                lines.append(f"  {key.replace('_', ' ')}: {value}")
        lines.append("  tables:")
        width = max((len(t.name) for t in ds.tables), default=0)
        for t in ds.tables:
            origin = f"from stage {t.stage}" if t.stage else "not in the manifest (uncommitted)"
            lines.append(
                f"    {t.name:<{width}}  {t.rows:>8} rows  schema {t.schema_version}  {origin}"
            )
        lines.append("  stages:")
        for st in ds.stages:
            params = json.dumps(dict(st.params), sort_keys=True)
            lines.append(f"    {st.stage}  {st.time}  params {params}")
            lines.append(f"      inputs: {st.inputs}")
    return lines


@click.command()
@store_option
@user_errors
def info(store_url: str) -> None:
    """Summarise a store: datasets, table sizes, splits, schema versions, provenance.

    For each dataset: videos per split, the videos' drop rule and ingest notes, every table
    with its rows, schema version and the manifest stage that wrote it, and each stage's
    parameters and input files.

    \b
    Example:
      clad-data info --store features.zarr
    """
    from pipeline.store import Store

    store = Store(store_url)
    for line in render(store_url, summarize(store)):
        click.echo(line)
