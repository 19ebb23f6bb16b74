"""The ``states:<name>`` stage: SCHEMA's state descriptions, embedded, as ``states/<name>``.

``states/<name>`` float32 [A, 6, Dd] (row a = action a; rows 0-2 "before", 3-5 "after") and the
table ``state_descriptions_<name>``. Actions are matched to the file's task-steps by name; where
several merged into one action, its entry is their mean.
Details: docs/data.md#state-descriptions-for-schema.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.encoders.text.base import NAME_PATTERN
from pipeline.encoders.text.states import (
    ImportedStates,
    MiniLMStates,
    TaskStep,
    file_hashes,
)
from pipeline.files.descriptors import Descriptor, Key, match_key, read_descriptors
from pipeline.store import StageRecord, Store
from schemas import InputError, StoreError, layout
from schemas.arrays import EVERY_CHUNK
from schemas.stages import INGEST, states_stage
from schemas.tables import STATE_DESCRIPTIONS

ENCODERS = ("import", "minilm")
VOCABULARIES = ("merged", "per-task")


@dataclass(frozen=True)
class StatesConfig:
    """Settings of one ``clad-data states`` run (saved in the manifest)."""

    dataset: str
    descriptors: Path  # the descriptors JSON
    features: Path | None = None  # import: the embedded descriptions, float [R, 6, D]
    indices: Path | None = None  # import: rows by "<Task>_<step>" (crosstask_idices.json)
    name: str | None = None  # array name under states/ (default: the encoder's name)
    encoder: str | None = None  # import (default with features) or minilm
    vocabulary: str | None = None  # merged or per-task (default: what the store's actions are)
    batch_size: int = 64  # minilm: texts per call
    device: str = "cpu"  # minilm: torch device

    def __post_init__(self) -> None:
        encoder = self.encoder or ("import" if self.features else "minilm")
        object.__setattr__(self, "encoder", encoder)
        if encoder not in ENCODERS:
            raise InputError(encoder, f"unknown encoder (known: {', '.join(ENCODERS)})", "encoder")
        if encoder == "import" and self.features is None:
            raise InputError("import", "needs --features FILE (.npy [A, 6, D])", "encoder")
        if encoder == "minilm" and (self.features or self.indices):
            raise InputError(
                "minilm", "embeds the texts: --features and --indices are for import", "encoder"
            )
        if self.indices is not None and self.features is None:
            raise InputError(self.indices, "orders the rows of --features: give both", "indices")
        if not NAME_PATTERN.match(self.array_name):
            raise InputError(self.array_name, "use letters, digits, '_' or '-'", "name")
        if self.vocabulary is not None and self.vocabulary not in VOCABULARIES:
            raise InputError(
                self.vocabulary, f"expected one of {', '.join(VOCABULARIES)}", "vocabulary"
            )
        if self.batch_size < 1:
            raise InputError(self.batch_size, "must be at least 1", "batch_size")

    @property
    def array_name(self) -> str:
        return self.name or str(self.encoder)

    def to_json(self, vocabulary: str) -> dict[str, Any]:
        """What decides the output (file contents are hashed separately, not their paths)."""
        files = {
            k: Path(v).name
            for k in ("descriptors", "features", "indices")
            if (v := getattr(self, k))
        }
        return {
            "encoder": self.encoder,
            "name": self.array_name,
            "vocabulary": vocabulary,
            "files": files,
        }


@dataclass(frozen=True)
class StatesResult:
    """What a states stage wrote (or found up to date)."""

    dataset: str
    name: str  # the array is states/<name>, the stage states:<name>
    encoder: str
    vocabulary: str
    n_actions: int
    n_task_steps: int
    n_merged: int  # actions made of several task-steps (their texts all kept)
    unnamed: tuple[int, ...]  # actions no task uses (no texts)
    dim: int
    source: str
    skipped: bool  # True when the stored states were already current


def import_states(store: Store, config: StatesConfig) -> StatesResult:
    """Match the descriptions to the store's actions, embed them, store array and table."""
    stage, dataset = states_stage(config.array_name), config.dataset
    with store.writing(dataset, stage):
        ingest = store.stage_digest(dataset, INGEST)
        if ingest is None:
            raise StoreError(
                store.path(dataset, layout.MANIFEST),
                f"no ingest stage: run clad-data ingest for {dataset!r} first",
                INGEST,
            )
        steps, n_actions = store_task_steps(store, dataset)
        vocabulary = choose_vocabulary(config.vocabulary, steps, n_actions)
        embedder = _embedder(config)
        table_name = layout.states_table(config.array_name)
        record = StageRecord(
            stage=stage,
            inputs={**file_hashes("descriptors", config.descriptors), **embedder.inputs()},
            params=config.to_json(vocabulary),
            upstream={INGEST: ingest},
            outputs=(
                layout.states_array(config.array_name),
                layout.table_path(dataset, table_name),
            ),
        )
        if store.is_current(dataset, record) and store.has_table(dataset, table_name):
            return _result(config, store.manifest(dataset)[stage]["report"], skipped=True)
        matched = match_descriptors(steps, read_descriptors(config.descriptors), config.descriptors)
        emb = embedder.embed(steps, matched, n_actions)
        report = _checked_report(steps, n_actions, vocabulary, emb, embedder.source)
        store.uncommit(dataset, stage)
        store.write_tables(dataset, {table_name: texts_table(steps, matched)})
        _write_array(store, config, emb, report)
        store.commit(dataset, replace(record, report=report))
    return _result(config, report, skipped=False)


def _embedder(config: StatesConfig) -> ImportedStates | MiniLMStates:
    if config.encoder == "import":
        assert config.features is not None  # StatesConfig.__post_init__
        return ImportedStates(config.features, config.indices)
    return MiniLMStates(config.dataset, config.batch_size, config.device)


def store_task_steps(store: Store, dataset: str) -> tuple[list[TaskStep], int]:
    """The store's task-steps in action order (then the order of ``task_index``), and A."""
    names = {t["task_index"]: t["name"] for t in store.read_table(dataset, "tasks").to_pylist()}
    actions = store.read_table(dataset, "actions").to_pylist()
    steps = []
    for action in actions:
        for task in dict.fromkeys(action["task_index"]):
            key = (match_key(names[task]), match_key(action["description"]))
            label = f"{names[task]}_{action['description']}"
            steps.append(TaskStep(action["action_index"], task, key, label))
    return steps, len(actions)


def choose_vocabulary(requested: str | None, steps: Sequence[TaskStep], n_actions: int) -> str:
    """``per-task`` when every action is one task-step, else ``merged``; a request for
    ``per-task`` on a store that merges is refused."""
    counts = np.bincount([s.action for s in steps], minlength=n_actions)
    merging = int((counts > 1).sum())
    if requested == "per-task" and merging:
        raise InputError(
            "per-task",
            f"the store merges task-steps ({merging} of its {n_actions} actions have several): "
            "ingest with --vocabulary per-task, or use --vocabulary merged (averages them)",
            "vocabulary",
        )
    return requested or ("merged" if merging else "per-task")


def match_descriptors(
    steps: Sequence[TaskStep], descriptors: dict[Key, Descriptor], path: Path
) -> list[Descriptor]:
    """Each task-step's entry of the descriptors file; a missing one names it."""
    matched = []
    for step in steps:
        if step.key not in descriptors:
            raise InputError(
                path, f"no entry for action {step.action} of the store", f"key {step.label!r}"
            )
        matched.append(descriptors[step.key])
    return matched


def texts_table(steps: Sequence[TaskStep], matched: Sequence[Descriptor]) -> pa.Table:
    """One row per (action, task-step, kind, position), in action then task-step order."""
    rows = []
    for step, entry in zip(steps, matched, strict=True):
        texts = [("description", 0, entry.description)]
        texts += [("before", i, text) for i, text in enumerate(entry.before)]
        texts += [("after", i, text) for i, text in enumerate(entry.after)]
        rows += [
            {"action_index": step.action, "task_index": step.task, "kind": kind,
             "position": position, "text": text}
            for kind, position, text in texts
        ]  # fmt: skip
    return pa.Table.from_pylist(rows, schema=STATE_DESCRIPTIONS)


def _checked_report(
    steps: Sequence[TaskStep], n_actions: int, vocabulary: str, emb: np.ndarray, source: str
) -> dict[str, Any]:
    """What the manifest records of the run, once the embeddings are the right shape."""
    if (
        emb.ndim != 3
        or emb.shape[:2] != (n_actions, layout.STATE_ROWS)
        or not np.isfinite(emb).all()
    ):
        raise InputError(
            source,
            f"embeddings {list(emb.shape)} are not finite [{n_actions}, {layout.STATE_ROWS}, D]",
            "states",
        )
    counts = np.bincount([s.action for s in steps], minlength=n_actions)
    return {
        "vocabulary": vocabulary,
        "actions": n_actions,
        "task_steps": len(steps),
        "merged": int((counts > 1).sum()),
        "unnamed": np.flatnonzero(counts == 0).tolist(),
        "dim": int(emb.shape[2]),
        "source": source,
    }


def _write_array(
    store: Store, config: StatesConfig, emb: np.ndarray, report: dict[str, Any]
) -> None:
    group = store.group(config.dataset).require_group(layout.STATES_GROUP)
    array = group.create_array(
        config.array_name,
        shape=emb.shape,
        chunks=emb.shape,  # A x 6 rows: one chunk, one read
        dtype="float32",
        compressors=None,
        overwrite=True,
        config=EVERY_CHUNK,  # a chunk not stored is damage, never zeros (schemas.arrays)
    )
    array[:] = emb
    array.attrs.update(
        {
            "encoder": config.encoder,
            "dim": report["dim"],
            "source": report["source"],
            "vocabulary": report["vocabulary"],
            "rows": "0-2 before, 3-5 after",
        }
    )


def _result(config: StatesConfig, report: dict[str, Any], skipped: bool) -> StatesResult:
    return StatesResult(
        dataset=config.dataset,
        name=config.array_name,
        encoder=str(config.encoder),
        vocabulary=report["vocabulary"],
        n_actions=report["actions"],
        n_task_steps=report["task_steps"],
        n_merged=report["merged"],
        unnamed=tuple(report["unnamed"]),
        dim=report["dim"],
        source=report["source"],
        skipped=skipped,
    )
