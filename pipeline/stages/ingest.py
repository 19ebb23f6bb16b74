"""Ingest: parse a dataset's raw annotations with its reader and commit the four base tables.

Everything is parsed and checked in memory before the store is opened for writing; then, unless
up to date, the old ``ingest`` entry is removed, the tables are staged and renamed into place,
and the entry is committed last. Details: docs/reliability.md#atomic-stages.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pyarrow.compute as pc

from pipeline.sources._parse import DATA_DIR
from pipeline.sources.base import IngestConfig, Ingested, get_source, known_sources
from pipeline.store import StageRecord, Store, hash_files
from schemas import InputError, SchemaError, stages
from schemas.tables import DROP_RULE_KEY, DROP_RULES, SCHEMA_ROUNDING_KEY, with_metadata
from schemas.validate import check_dense_index, check_references, validate_table

STAGE = stages.INGEST
# Bump when what the readers write changes for the same inputs (recorded in the params, so an
# older store's ingest is out of date). 2: videos.list_position; 3: the schema_rounding metadata.
TABLES_VERSION = 3
NOTES_KEY = "ingest_notes"  # videos-table metadata: the reader's notes, as a JSON list


@dataclass(frozen=True)
class IngestResult:
    """What an ingest run found or wrote."""

    dataset: str
    up_to_date: bool  # True: the store already held exactly these tables; nothing written
    counts: Mapping[str, int]  # table -> rows
    splits: Mapping[str, int]  # split -> videos
    notes: tuple[str, ...]  # the reader's notes (e.g. videos in no published split)
    digest: str  # the manifest digest of this ingest


def run_ingest(store: Store, config: IngestConfig) -> IngestResult:
    """Parse ``config.raw`` with the dataset's reader and commit its tables to ``store``."""
    try:
        source = get_source(config.dataset)
    except KeyError:
        known = ", ".join(known_sources())
        raise InputError(config.dataset, f"unknown dataset; known: {known}", "DATASET") from None
    if not Path(config.raw).exists():
        raise InputError(config.raw, "raw data not found", "--raw")
    ingested = source.read(config)
    name = config.store_name
    check_ingested(ingested, name)
    tables = ingested.tables()
    record = StageRecord(
        STAGE,
        inputs=input_hashes(ingested.input_files, Path(config.raw)),
        params=_params(config),
        outputs=tuple(tables),
        # where from, and whether the simulator made it (reports never set published numbers
        # beside simulated data); not in the digest
        report={"raw": str(Path(config.raw).resolve()), "provenance": provenance(config)},
    )
    result = IngestResult(
        dataset=name,
        up_to_date=False,
        counts={table: rows.num_rows for table, rows in tables.items()},
        splits=dict(sorted(Counter(ingested.videos.column("split").to_pylist()).items())),
        notes=ingested.notes,
        digest=record.digest,
    )
    with store.writing(name, STAGE):
        written = all(store.has_table(name, table) for table in tables)
        if written and store.is_current(name, record):
            return replace(result, up_to_date=True)
        metadata = {
            DROP_RULE_KEY: ingested.drop_rule,
            SCHEMA_ROUNDING_KEY: ingested.schema_rounding,
            NOTES_KEY: json.dumps(list(ingested.notes)),
        }
        store.uncommit(name, STAGE)
        store.write_tables(name, tables, extra_metadata={"videos": metadata})
        store.commit(name, record)
    return result


SIMULATION_RECORDS = ("simulation.json", "generation.json")  # pipeline.simulate's records


def provenance(config: IngestConfig) -> dict[str, Any]:
    """What the store will say about where a dataset came from: simulated or not (the
    simulator's record beside the release), the release folder, and the curation."""
    raw = Path(config.raw).resolve()
    folder = raw if raw.is_dir() else raw.parent
    generator = None
    for place in (folder, folder.parent):
        for name in SIMULATION_RECORDS:
            record = place / name
            if generator is None and record.is_file():
                generator = _generator(record)
    curation = {"split": _params(config)["split"], **dict(config.options)}
    return {"simulated": generator is not None, "generator": generator, "release": raw.name,
            "curation": curation | ({"name": config.name} if config.name else {})}  # fmt: skip


def _generator(record: Path) -> str | None:
    """The simulator that wrote ``record``, or None when it is not one of ours."""
    try:
        generator = json.loads(record.read_text()).get("generator")
    except (OSError, ValueError, AttributeError):
        return None
    return (
        generator
        if isinstance(generator, str) and generator.startswith("pipeline.simulate")
        else None
    )


def check_ingested(ingested: Ingested, dataset: str) -> None:
    """Raise ``SchemaError`` when a reader's tables break the contract or disagree."""
    for name, table in ingested.tables().items():
        tagged = table.cast(with_metadata(table.schema, dataset))
        validate_table(tagged, name, f"{dataset} {name} table", dataset)
    if ingested.drop_rule not in DROP_RULES:
        raise SchemaError(dataset, f"drop rule {ingested.drop_rule!r} not in {DROP_RULES}")
    n_tasks = check_dense_index(ingested.tasks, "task_index", f"{dataset} tasks table")
    n_actions = check_dense_index(ingested.actions, "action_index", f"{dataset} actions table")
    for table, column, n in (
        (ingested.actions, "task_index", n_tasks),
        (ingested.videos, "task_index", n_tasks),
        (ingested.steps, "action_index", n_actions),
    ):
        check_references(table.column(column), n, f"{dataset} table", column)
    ids = ingested.videos.column("video_id")
    if len(set(ids.to_pylist())) != len(ids):
        raise SchemaError(f"{dataset} videos table", "duplicate video ids", "video_id")
    stray = pc.is_in(ingested.steps.column("video_id"), value_set=ids.combine_chunks())
    if not pc.all(stray).as_py():
        raise SchemaError(f"{dataset} steps table", "steps of a video not in videos", "video_id")


def _params(config: IngestConfig) -> dict:
    """The config as recorded: a split file by name (its content is hashed with the inputs), so
    the same inputs in another directory are still up to date."""
    params = {**config.to_json(), "tables_version": TABLES_VERSION}
    if Path(config.split).is_file():
        params["split"] = f"file:{Path(config.split).name}"
    return params


def input_hashes(files: Iterable[Path], raw: Path) -> dict[str, str]:
    """Content hashes keyed by path relative to ``--raw``; shipped lists as ``package:<name>``."""
    root = raw if raw.is_dir() else raw.parent
    groups: dict[str, list[Path]] = {"raw": [], "package": [], "external": []}
    for path in files:
        if path.is_relative_to(root):
            groups["raw"].append(path)
        elif path.is_relative_to(DATA_DIR):
            groups["package"].append(path)
        else:  # a split file the user named
            groups["external"].append(path)
    hashes = hash_files(groups["raw"], root=root)
    hashes |= {f"package:{k}": v for k, v in hash_files(groups["package"], DATA_DIR).items()}
    external = {Path(k).name: v for k, v in hash_files(groups["external"]).items()}
    hashes |= {f"external:{k}": v for k, v in external.items()}
    return hashes
