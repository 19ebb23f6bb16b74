"""The ``materialise:<setting>_T<N>`` stage: the window tensors training reads.

Under ``windows/<setting>_T<N>/`` (``schemas.layout``): ``obs``, ``text``, ``actions``, ``task``,
``split`` and the train split's min / max (docs/design.md §4), row w of each being the table's
row w; uncompressed (docs/design.md §8), ``CHUNK_WINDOWS`` windows a chunk.
Details: docs/data.md#the-store.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from tqdm import tqdm

from pipeline.curation import NO_FRAME
from pipeline.store import StageRecord, Store
from schemas import SCHEMA_VERSION, SPLITS, StoreError, layout, stages
from schemas.arrays import EVERY_CHUNK
from schemas.groups import WindowsAttrs
from schemas.stages import materialise_stage
from schemas.windows import REPORT_WINDOWS

if TYPE_CHECKING:
    import zarr

CHUNK_WINDOWS = 256
BLOCK_CHUNKS = 32  # chunks gathered per features read (8192 windows)


@dataclass(frozen=True)
class MaterialiseResult:
    """What a materialise stage wrote (or found up to date)."""

    dataset: str
    name: str  # <setting>_T<N>
    n_windows: int
    obs_dim: int
    text_encoder: str | None  # None: no text stage existed, text arrays not written
    text_dim: int | None
    skipped: bool
    notes: tuple[str, ...] = ()


def materialise_windows(
    store: Store,
    dataset: str,
    setting: str,
    horizon: int,
    text_encoder: str | None = None,
    force: bool = False,
) -> MaterialiseResult:
    """Write the window tensors of ``windows_<setting>_T<horizon>`` into the store (``force``:
    even when up to date). Every precondition (``check_materialisable``) is checked before the
    first write."""
    name = layout.windows_name(setting, horizon)
    with store.writing(dataset, materialise_stage(setting, horizon)):
        encoder = pick_text_encoder(store, dataset, text_encoder)
        record = _stage_record(store, dataset, setting, horizon, encoder)
        notes = () if encoder else (f"no text stage in {dataset!r}: wrote {name} without text",)
        where = layout.window_group(setting, horizon)
        if not force and store.is_current(dataset, record):
            stored = store.read_group(dataset, where).attrs
            return _result(WindowsAttrs.from_attrs(stored, store.path(dataset, where)), notes, True)
        table = layout.windows_table(setting, horizon)
        windows = store.read_table(dataset, table)
        checked = check_materialisable(store, dataset, setting, horizon, windows, encoder)
        store.uncommit(dataset, record.stage)
        out = store.group(dataset).require_group(where)
        obs_dim, text_dim = _write_arrays(out, store.read_group(dataset), checked, windows, encoder)
        attrs = WindowsAttrs(
            dataset, setting, horizon, layout.obs_frames(setting), len(checked.rows), obs_dim,
            encoder,
            text_dim, SCHEMA_VERSION, record.digest,
        )  # fmt: skip
        out.attrs.update(attrs.to_attrs())
        checksums = {
            f"{where}/{array}": store.checksum(dataset, f"{where}/{array}")
            for array in sorted(out.array_keys())
        }
        report = {REPORT_WINDOWS: len(checked.rows)}  # readers check the arrays' shapes by it
        store.commit(dataset, replace(record, checksums=checksums, report=report))
    return _result(attrs, notes, skipped=False)


@dataclass(frozen=True)
class Checked:
    """What ``check_materialisable`` computed on the way (so it is not computed twice)."""

    rows: np.ndarray  # int64 [W, 2, M] rows of ``features`` (-1: none, an averaged setting)
    split: np.ndarray  # int8 [W] index into SPLITS
    actions: np.ndarray  # int32 [W, T]
    setting: str


def check_materialisable(
    store: Store,
    dataset: str,
    setting: str,
    horizon: int,
    windows: pa.Table,
    encoder: str | None,
) -> Checked:
    """Raise ``StoreError`` unless ``windows`` can be materialised: features (and the text
    stage, when one is used) committed and of the current ingest, every frame row inside its
    video, every action with an embedding, and train windows to fit the min-max scaling on."""
    path = store.table_path(dataset, layout.windows_table(setting, horizon))
    store.require_fresh(dataset, stages.FEATURES, "clad-data features import")
    if encoder:
        store.require_fresh(dataset, stages.text_stage(encoder), "clad-data text")
    rows = frame_rows(store, dataset, windows, path, averaged=layout.obs_frames(setting) == 1)
    split = _split_codes(windows)
    if not (split == SPLITS.index("train")).any():
        raise StoreError(path, "no train windows to fit the min-max scaling on", "split")
    actions = _fixed_lists(windows, "actions", horizon, path).astype(np.int32)
    if encoder:
        n_emb = _array(store.group(dataset, mode="r"), layout.text_array(encoder)).shape[0]
        if actions.size and actions.max() >= n_emb:
            where = store.path(dataset, layout.text_array(encoder))
            raise StoreError(where, f"action {actions.max()} has no embedding (A={n_emb})", "text")
    return Checked(rows, split, actions, setting)


def _write_arrays(
    out: zarr.Group, group: zarr.Group, checked: Checked, windows: pa.Table, encoder: str | None
) -> tuple[int, int | None]:
    """Write every window array of ``out``; returns obs_dim and text_dim (None without text)."""
    averaged = layout.obs_frames(checked.setting) == 1
    obs_dim = _write_obs(out, _array(group, layout.FEATURES), checked.rows, checked.split, averaged)
    for name, values in (
        ("actions", checked.actions),
        ("task", windows.column("task_index").to_numpy().astype(np.int32)),
        ("split", checked.split),
    ):
        _create(out, name, values.shape, str(values.dtype))[:] = values
    text_dim = None
    if encoder:
        emb = np.asarray(_array(group, layout.text_array(encoder))[:])
        text_dim = _write_text(out, emb, checked.actions, checked.split)
    else:  # an earlier run's text would not match these windows
        for stale in ("text", "text_min", "text_max"):
            if stale in out:
                del out[stale]
    return obs_dim, text_dim


def _array(group: zarr.Group, path: str) -> zarr.Array:
    """The array ``path`` of ``group`` (where the callers found or checked a stage's array)."""
    import zarr

    node = group[path]
    if not isinstance(node, zarr.Array):
        raise StoreError(f"{group.store_path}/{path}", "a group where an array belongs")
    return node


def _result(attrs: WindowsAttrs, notes: tuple[str, ...], skipped: bool) -> MaterialiseResult:
    return MaterialiseResult(
        dataset=attrs.dataset,
        name=layout.windows_name(attrs.setting, attrs.horizon),
        n_windows=attrs.n_windows,
        obs_dim=attrs.obs_dim,
        text_encoder=attrs.text_encoder,
        text_dim=attrs.text_dim,
        skipped=skipped,
        notes=notes,
    )


def pick_text_encoder(store: Store, dataset: str, requested: str | None) -> str | None:
    """The text embeddings to use: the one named, else the only one present, else None."""
    present = stages.subjects(store.manifest(dataset), stages.TEXT)
    where = store.path(dataset, layout.MANIFEST)
    if requested is not None:
        if requested not in present:
            listed = ", ".join(present) or "none"
            missing = stages.text_stage(requested)
            raise StoreError(where, f"no {missing} stage (present: {listed})", "text")
        return requested
    if len(present) > 1:
        raise StoreError(where, f"several text encoders ({', '.join(present)}): name one", "text")
    return present[0] if present else None


def _stage_record(
    store: Store, dataset: str, setting: str, horizon: int, encoder: str | None
) -> StageRecord:
    upstream = {}
    text = (stages.text_stage(encoder),) if encoder else ()
    for stage in (stages.windows_stage(setting, horizon), stages.FEATURES, *text):
        digest = store.stage_digest(dataset, stage)
        if digest is None:
            features = stage == stages.FEATURES
            hint = "clad-data features import" if features else "clad-data windows"
            raise StoreError(store.path(dataset, layout.MANIFEST), f"run {hint} first", stage)
        upstream[stage] = digest
    return StageRecord(
        stage=materialise_stage(setting, horizon),
        inputs={},
        params={
            "setting": setting,
            "T": horizon,
            "M": layout.obs_frames(setting),
            "text": encoder,
            "chunk_windows": CHUNK_WINDOWS,
        },
        upstream=upstream,
        outputs=(layout.window_group(setting, horizon),),
    )


def frame_rows(
    store: Store, dataset: str, windows: pa.Table, path: str, averaged: bool = False
) -> np.ndarray:
    """int64 [W, 2, M]: rows of ``features`` holding each window's o_s and o_g frames.

    ``path`` names the windows table in errors. An averaged setting's observation lists 1 to M
    frames (``NO_FRAME`` fills the rest); any other lists exactly M.
    """
    group = store.group(dataset, mode="r")
    if layout.OFFSETS not in group or layout.FEATURES not in group:
        raise StoreError(
            store.path(dataset), "no features: run clad-data features import", "features"
        )
    offsets = np.asarray(_array(group, layout.OFFSETS)[:]).astype(np.int64)
    video_ids = store.read_table(dataset, "videos").column("video_id")
    video = pc.index_in(windows.column("video_id"), value_set=video_ids)
    if video.null_count:
        raise StoreError(path, "window of a video not in the videos table", "video_id")
    video = video.to_numpy(zero_copy_only=False).astype(np.int64)
    n_frames = (offsets[1:] - offsets[:-1])[video]
    rows = []
    for column in ("obs_start_frames", "obs_goal_frames"):
        frames = _frame_lists(windows, column, path, 1 if averaged else layout.M_FRAMES)
        listed = frames != NO_FRAME
        if ((listed & (frames < 0)) | (frames >= n_frames[:, None])).any():
            raise StoreError(path, "frame index outside its video's features", column)
        rows.append(np.where(listed, frames + offsets[video][:, None], NO_FRAME))
    return np.stack(rows, axis=1)


def _frame_lists(table: pa.Table, column: str, path: str, fewest: int) -> np.ndarray:
    """int64 [W, M] of an observation's frames, lists of ``fewest`` to M frames padded with
    ``NO_FRAME`` (an averaged setting's observation cut by the video's edge)."""
    values = table.column(column).combine_chunks()
    lengths = pc.list_value_length(values).to_numpy(zero_copy_only=False)
    if ((lengths < fewest) | (lengths > layout.M_FRAMES)).any():
        span = layout.M_FRAMES if fewest == layout.M_FRAMES else f"{fewest} to {layout.M_FRAMES}"
        raise StoreError(path, f"lists must have {span} values", column)
    flat = pc.list_flatten(values).to_numpy(zero_copy_only=False).astype(np.int64)
    out = np.full((table.num_rows, layout.M_FRAMES), NO_FRAME, np.int64)
    out[np.arange(layout.M_FRAMES)[None, :] < lengths[:, None]] = flat
    return out


def _fixed_lists(table: pa.Table, column: str, width: int, path: str) -> np.ndarray:
    """list<int32> column whose lists all have ``width`` values -> int64 [rows, width]."""
    values = table.column(column).combine_chunks()
    if table.num_rows and pc.any(pc.not_equal(pc.list_value_length(values), width)).as_py():
        raise StoreError(path, f"lists must have {width} values", column)
    flat = pc.list_flatten(values).to_numpy(zero_copy_only=False)
    return flat.astype(np.int64).reshape(table.num_rows, width)


def _split_codes(windows: pa.Table) -> np.ndarray:
    codes = pc.index_in(windows.column("split"), value_set=pa.array(SPLITS))
    return codes.to_numpy(zero_copy_only=False).astype(np.int8)


def _create(group: zarr.Group, name: str, shape: tuple[int, ...], dtype: str) -> zarr.Array:
    chunks = (CHUNK_WINDOWS, *shape[1:])
    return group.create_array(
        name, shape=shape, chunks=chunks, dtype=dtype, compressors=None, overwrite=True,
        config=EVERY_CHUNK,
    )  # fmt: skip


def _write_obs(
    out: zarr.Group, features: zarr.Array, rows: np.ndarray, split: np.ndarray, averaged: bool
) -> int:
    """Gather features block by block (one read each) into ``obs`` (``averaged``: each
    observation's frame mean); write its train min-max."""
    n, dim = len(rows), int(features.shape[1])
    obs_dim = dim if averaged else layout.M_FRAMES * dim
    obs = _create(out, "obs", (n, 2, obs_dim), "float32")
    lo = np.full(obs_dim, np.inf, np.float32)
    hi = np.full(obs_dim, -np.inf, np.float32)
    block = CHUNK_WINDOWS * BLOCK_CHUNKS
    for start in tqdm(range(0, n, block), desc="obs", unit="block", leave=False):
        wanted = rows[start : start + block]
        unique, inverse = np.unique(np.maximum(wanted, 0), return_inverse=True)
        gathered = np.asarray(features.oindex[unique, :])  # one read of the block's rows
        values = gathered[inverse.reshape(-1)].reshape(*wanted.shape, dim)
        if averaged:
            values = mean_frames(values, wanted != NO_FRAME)
        values = values.reshape(len(wanted), 2, obs_dim)
        obs[start : start + len(wanted)] = values
        train = values[split[start : start + block] == SPLITS.index("train")]
        if len(train):
            lo = np.minimum(lo, train.min(axis=(0, 1)))
            hi = np.maximum(hi, train.max(axis=(0, 1)))
    _write_norm(out, "obs", lo, hi)
    return obs_dim


def mean_frames(values: np.ndarray, listed: np.ndarray) -> np.ndarray:
    """float32 [B, 2, D]: the mean of each observation's listed frames (``values`` [B, 2, M, D],
    ``listed`` bool [B, 2, M]), summed in frame order in float32 as ``np.mean`` does it."""
    total = np.zeros((*values.shape[:2], values.shape[3]), np.float32)
    for m in range(values.shape[2]):
        total += np.where(listed[:, :, m, None], values[:, :, m], np.float32(0))
    return total / listed.sum(axis=2)[..., None].astype(np.float32)


def _write_norm(out: zarr.Group, prefix: str, lo: np.ndarray, hi: np.ndarray) -> None:
    if not np.isfinite(lo).all():
        raise StoreError(out.path, "no train windows to fit the min-max scaling", "split")
    for suffix, values in (("min", lo), ("max", hi)):
        array = out.create_array(
            f"{prefix}_{suffix}",
            shape=values.shape,
            dtype="float32",
            compressors=None,
            overwrite=True,
            config=EVERY_CHUNK,
        )
        array[:] = values


def _write_text(out: zarr.Group, emb: np.ndarray, actions: np.ndarray, split: np.ndarray) -> int:
    """N_s, N_g = embeddings of each window's first and last action -> ``text`` [W, 2, Dt]."""
    text = emb[actions[:, [0, -1]]].astype(np.float32)
    _create(out, "text", text.shape, "float32")[:] = text
    train = text[split == SPLITS.index("train")]  # not empty: the obs min-max checked it
    _write_norm(out, "text", train.min(axis=(0, 1)), train.max(axis=(0, 1)))
    return int(emb.shape[1])
