"""``clad-data info``: a readable summary of a store."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import click

from pipeline.commands.common import store_option

if TYPE_CHECKING:
    from schemas.reader import StoreReader


@dataclass(frozen=True)
class TableSummary:
    name: str
    rows: int
    schema_version: str
    stages: tuple[str, ...]  # the manifest stages that list it among their outputs; (): uncommitted


@dataclass(frozen=True)
class StageSummary:
    stage: str
    time: str
    params: Mapping[str, Any]
    inputs: str  # e.g. "annotations/ (2750 files), tasks_primary.txt"
    upstream: tuple[str, ...]  # the stages it was built from
    source: str | None  # the directory it read (ingest --raw, features --from), when recorded


@dataclass(frozen=True)
class ArraySummary:
    name: str  # path inside the dataset's Zarr group, e.g. "text/minilm"
    shape: tuple[int, ...]
    dtype: str
    about: str  # e.g. "2750/2750 videos with features", "encoder minilm"


@dataclass(frozen=True)
class DatasetSummary:
    name: str
    tables: tuple[TableSummary, ...]
    splits: Mapping[str, int]  # split -> videos
    video_meta: Mapping[str, str]  # the videos table's clad.* metadata
    stages: tuple[StageSummary, ...]
    arrays: tuple[ArraySummary, ...]
    provenance: Mapping[str, Any] = field(default_factory=dict)  # ingest's: simulated, curation


def summarize(store: StoreReader) -> list[DatasetSummary]:
    """Every dataset of ``store``: tables, splits and the stages that wrote them."""
    from schemas import StoreError

    names = store.datasets()
    if not names:
        raise StoreError(store.url, "no datasets here: run clad-data ingest first")
    return [_summarize_dataset(store, name) for name in names]


def _summarize_dataset(store: StoreReader, dataset: str) -> DatasetSummary:
    manifest = store.manifest(dataset)
    names = store.tables(dataset)
    tables = []
    for name in names:
        meta = store.table_metadata(dataset, name)
        rows = store.table_rows(dataset, name)
        tables.append(
            TableSummary(name, rows, meta.get("schema_version", "?"), _writers(manifest, name))
        )
    splits, video_meta = {}, {}
    if "videos" in names:
        videos = store.read_table(dataset, "videos", validate=False)
        splits = dict(Counter(videos.column("split").to_pylist()).most_common())
        video_meta = store.table_metadata(dataset, "videos")
    stages = tuple(
        StageSummary(
            stage,
            rec.get("time", "?"),
            rec.get("params", {}),
            _inputs(rec.get("inputs", {})),
            tuple(rec.get("upstream", {})),
            rec.get("report", {}).get("raw") or rec.get("report", {}).get("source"),
        )
        for stage, rec in manifest.items()
    )
    arrays = _arrays(store, dataset, manifest)
    provenance = store.provenance(dataset)
    return DatasetSummary(dataset, tuple(tables), splits, video_meta, stages, arrays, provenance)


def _writers(manifest: Mapping[str, Any], table: str) -> tuple[str, ...]:
    return tuple(
        stage
        for stage, record in manifest.items()
        if any(o.rsplit("/", 1)[-1].removesuffix(".parquet") == table for o in record["outputs"])
    )


def _arrays(
    store: StoreReader, dataset: str, manifest: Mapping[str, Any]
) -> tuple[ArraySummary, ...]:
    """The feature, text and window arrays of the dataset's Zarr group (none before import)."""
    import zarr

    from schemas import CladDataError, layout, stages

    try:
        group = store.read_group(dataset)
    except CladDataError:
        return ()
    found: list[tuple[str, zarr.Array, str]] = []
    features = group.get(layout.FEATURES)
    if isinstance(features, zarr.Array):
        report = manifest.get(stages.FEATURES, {}).get("report", {})
        about = f"{report.get('with_features', '?')}/{report.get('n_videos', '?')} videos"
        found.append((layout.FEATURES, features, about + " with features"))
    text_group = group.get(layout.TEXT_GROUP)
    if isinstance(text_group, zarr.Group):
        for name, array in sorted(text_group.arrays(), key=lambda member: member[0]):
            source = array.attrs.get("source")
            about = f"encoder {array.attrs.get('encoder', '?')}" + (f", {source}" if source else "")
            found.append((layout.text_array(name), array, about))
    windows_group = group.get(layout.WINDOWS_GROUP)
    if isinstance(windows_group, zarr.Group):
        for name, windows in sorted(windows_group.groups(), key=lambda member: member[0]):
            obs = windows.get("obs")
            if isinstance(obs, zarr.Array):
                text = windows.attrs.get("text_encoder")
                about = f"obs [W, 2, M*D]; text {text}" if text else "obs [W, 2, M*D]; no text"
                found.append((f"{layout.WINDOWS_GROUP}/{name}/obs", obs, about))
    return tuple(ArraySummary(n, tuple(a.shape), str(a.dtype), about) for n, a, about in found)


def _inputs(inputs: Mapping[str, str], shown: int = 4) -> str:
    """Input files grouped by their top folder: ``annotations/ (2750 files), videos_val.csv``."""
    groups = Counter(
        key.split("/", 1)[0] + "/" if "/" in key and not key.startswith("external:") else key
        for key in inputs
    )
    parts = [f"{name} ({n} files)" if n > 1 else name for name, n in groups.items()]
    more = f", ... ({len(parts) - shown} more)" if len(parts) > shown else ""
    return (", ".join(parts[:shown]) + more) or "none"


def _provenance(found: Mapping[str, Any]) -> str:
    """``simulated (pipeline.simulate.crosstask), release crosstask_release, split plate, ...``"""
    made = f"simulated ({found.get('generator')})" if found.get("simulated") else "a release"
    curation = ", ".join(f"{k} {v}" for k, v in found.get("curation", {}).items())
    return f"{made}, folder {found.get('release', '?')}" + (f", {curation}" if curation else "")


def render(store_url: str, datasets: list[DatasetSummary]) -> list[str]:
    """The lines ``info`` prints."""
    lines = [f"store {store_url}: {len(datasets)} dataset(s)"]
    for ds in datasets:
        lines.append(f"\n{ds.name}")
        if ds.provenance:
            lines.append("  provenance: " + _provenance(ds.provenance))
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
            origin = (
                f"from stage{'s' if len(t.stages) > 1 else ''} {', '.join(t.stages)}"
                if t.stages
                else "not in the manifest (uncommitted)"
            )
            lines.append(
                f"    {t.name:<{width}}  {t.rows:>8} rows  schema {t.schema_version}  {origin}"
            )
        if ds.arrays:
            lines.append("  arrays:")
            width = max(len(a.name) for a in ds.arrays)
            for a in ds.arrays:
                shape = " x ".join(str(n) for n in a.shape)
                lines.append(f"    {a.name:<{width}}  {shape} {a.dtype}  {a.about}")
        lines.append("  stages:")
        for st in ds.stages:
            params = json.dumps(dict(st.params), sort_keys=True)
            lines.append(f"    {st.stage}  {st.time}  params {params}")
            if st.source:
                lines.append(f"      from: {st.source}")
            lines.append(f"      inputs: {st.inputs}")
            if st.upstream:
                lines.append(f"      built on: {', '.join(st.upstream)}")
    return lines


@click.command()
@store_option
def info(store_url: str) -> None:
    """Summarise a store: datasets, table sizes, splits, schema versions, provenance.

    For each dataset: videos per split, the videos' drop rule and ingest notes, every table
    with its rows, schema version and the manifest stages that wrote it, the feature, text
    and window arrays with their shapes, and each stage's parameters, source directory,
    input files and the stages it was built on.

    \b
    Example:
      clad-data info --store features.zarr
    """
    from schemas.reader import StoreReader

    store = StoreReader(store_url)
    for line in render(store_url, summarize(store)):
        click.echo(line)
