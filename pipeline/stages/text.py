"""The ``text:<name>`` stage: one embedding per action description, stored as ``text/<name>``.

The array is float32 [A, Dt], row a = action index a of the ``actions`` table, with attrs
naming the encoder, its dimension and where its weights came from. The stage reads the
``ingest`` stage, so a re-ingest makes it out of date. The stage runs under the dataset's
writer lock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.encoders.text.base import TextConfig, build_encoder
from pipeline.store import StageRecord, Store
from schemas import InputError, StoreError, layout
from schemas.arrays import EVERY_CHUNK
from schemas.stages import INGEST, text_stage


@dataclass(frozen=True)
class TextResult:
    """What a text stage wrote (or found up to date)."""

    dataset: str
    name: str  # the array is text/<name>, the stage text:<name>
    encoder: str
    n_actions: int
    dim: int
    source: str
    skipped: bool  # True when the stored embeddings were already current


def embed_actions(store: Store, config: TextConfig) -> TextResult:
    """Encode every action description of ``config.dataset`` and store the embeddings."""
    stage = text_stage(config.array_name)
    with store.writing(config.dataset, stage):
        ingest = store.stage_digest(config.dataset, INGEST)
        if ingest is None:
            raise StoreError(
                store.path(config.dataset, layout.MANIFEST),
                f"no ingest stage: run clad-data ingest for {config.dataset!r} first",
                INGEST,
            )
        actions = store.read_table(config.dataset, "actions")
        descriptions = actions.column("description").to_pylist()
        encoder = build_encoder(config)
        record = StageRecord(
            stage=stage,
            inputs=encoder.inputs(),
            params=config.to_json(),
            upstream={INGEST: ingest},
            outputs=(layout.text_array(config.array_name),),
        )
        if store.is_current(config.dataset, record):
            return _result(config, encoder, len(descriptions), skipped=True)
        emb = np.asarray(encoder.encode(descriptions), dtype=np.float32)
        if emb.shape != (len(descriptions), encoder.dim):
            raise InputError(
                config.encoder,
                f"encoder gave {emb.shape}, expected ({len(descriptions)}, {encoder.dim})",
                "dim",
            )
        store.uncommit(config.dataset, record.stage)
        _write(store, config, encoder, emb)
        store.commit(config.dataset, record)
    return _result(config, encoder, len(descriptions), skipped=False)


def _write(store: Store, config: TextConfig, encoder, emb: np.ndarray) -> None:
    group = store.group(config.dataset).require_group(layout.TEXT_GROUP)
    array = group.create_array(
        config.array_name,
        shape=emb.shape,
        chunks=emb.shape,  # A is at most a few thousand: one chunk, one read
        dtype="float32",
        compressors=None,
        overwrite=True,
        config=EVERY_CHUNK,  # a chunk not stored is damage, never zeros (schemas.arrays)
    )
    array[:] = emb
    array.attrs.update(
        {"encoder": config.encoder, "dim": int(emb.shape[1]), "source": encoder.source}
    )


def _result(config: TextConfig, encoder, n: int, skipped: bool) -> TextResult:
    return TextResult(
        dataset=config.dataset,
        name=config.array_name,
        encoder=config.encoder,
        n_actions=n,
        dim=encoder.dim,
        source=encoder.source,
        skipped=skipped,
    )
