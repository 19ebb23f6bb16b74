"""Reading materialised windows for training: named ``Batch``es of obs, text, actions, task.

``WindowStore.open`` reads ``<store>/<dataset>/windows/<setting>_T<N>/`` (``schemas.layout``),
written by ``clad-data windows`` after the features import, through ``schemas.reader`` (``clad``
never opens a store any other way). The window tensors are loaded into memory when they fit
under a limit (a CrossTask tensor is ~135 MB, docs/design.md §8), and read from Zarr otherwise.

Which windows make a batch is ``clad.data.batches``'s plan; this module reads them: ``get`` any rows in
one vectorised read, ``read`` a sequence of batches (a streamed store reads each chunk whole, so
batches in store order read every chunk once). Zarr handles are opened lazily in the process that
reads and dropped when the store is pickled, so a forked or unpickled copy opens its own.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from schemas import SPLITS, StoreError, layout, stages
from schemas.arrays import Expect, check_chunks, check_finite, load_checked
from schemas.groups import WindowsAttrs
from schemas.reader import StoreReader
from schemas.stages import materialise_stage
from schemas.staleness import stale_links
from schemas.validate import check_transitions
from schemas.windows import CheckedWindows, open_windows

if TYPE_CHECKING:
    from schemas.reader import Array

BUFFER_CHUNKS = 8  # chunks a streamed ``read`` keeps: batches in store order read each once


@dataclass(frozen=True)
class WindowsMeta:
    """What the window tensors are: sizes read from the store, never typed in."""

    dataset: str
    setting: str  # pdpp, kepp or fmb
    horizon: int  # T
    m_frames: int  # M frames per observation
    n_tasks: int  # C
    n_actions: int  # A
    obs_dim: int  # O = M * D
    text_dim: int  # Dt (0 when the windows were materialised without text)
    text_encoder: str | None
    n_windows: int  # W
    schema_version: str
    digest: str  # the materialise stage's digest: identifies exactly these tensors

    @classmethod
    def of(cls, attrs: WindowsAttrs, dataset: str, n_tasks: int, n_actions: int) -> WindowsMeta:
        """From the windows group's attributes; ``dataset``: the name the store holds it under."""
        return cls(
            dataset=dataset,
            setting=attrs.setting,
            horizon=attrs.horizon,
            m_frames=attrs.m_frames,
            n_tasks=n_tasks,
            n_actions=n_actions,
            obs_dim=attrs.obs_dim,
            text_dim=attrs.text_dim or 0,
            text_encoder=attrs.text_encoder,
            n_windows=attrs.n_windows,
            schema_version=attrs.schema_version,
            digest=attrs.digest,
        )


@dataclass(frozen=True)
class Norm:
    """Per-dimension min / max over the train split (the VAE's [0, 1] scaling)."""

    obs_min: np.ndarray  # float32 [O]
    obs_max: np.ndarray  # float32 [O]
    text_min: np.ndarray  # float32 [Dt]
    text_max: np.ndarray  # float32 [Dt]


@dataclass(frozen=True)
class Labels:
    """What every window is, small enough to hold in memory whatever the store's size."""

    actions: np.ndarray  # int64 [W, T]
    task: np.ndarray  # int64 [W]
    split: np.ndarray  # int8 [W], index into SPLITS
    action_descriptions: tuple[str, ...]  # [A], from the actions table
    task_names: tuple[str, ...]  # [C], from the tasks table


@dataclass
class Batch:
    """B windows: obs [B, 2, O] and text [B, 2, Dt] float32 (start, goal); actions [B, T],
    task [B] and index [B] (window rows) int64."""

    obs: torch.Tensor
    text: torch.Tensor
    actions: torch.Tensor
    task: torch.Tensor
    index: torch.Tensor

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        return Batch(*(t.to(device, non_blocking=non_blocking) for t in self._tensors()))

    def _tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.obs, self.text, self.actions, self.task, self.index)


def _default_memory_limit() -> int:
    try:  # a quarter of physical memory leaves room for the model and the workers
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 4
    except (ValueError, OSError, AttributeError):
        return 4 << 30


class WindowStore:
    """The materialised windows of one dataset, setting and horizon (``WindowStore.open``)."""

    def __init__(
        self,
        reader: StoreReader,
        meta: WindowsMeta,
        norm: Norm,
        labels: Labels,
        chunk: int,
        memory: dict[str, np.ndarray] | None = None,
        stale: tuple[str, ...] = (),
    ):
        self.reader, self.meta, self.norm, self.labels = reader, meta, norm, labels
        self.chunk = chunk  # windows per Zarr chunk
        self.group_path = layout.window_group(meta.setting, meta.horizon)
        self.stale = stale  # broken upstream links of these windows (opened with allow_stale)
        self._memory = memory or {}  # "obs", "text" when loaded: float32 [W, 2, O], [W, 2, Dt]
        self._arrays: dict[str, Array] = {}  # this process's Zarr handles (``_handles``)
        self._pid: int | None = None
        self._video_ids: np.ndarray | None = None  # read from the windows table when first asked

    @classmethod
    def open(
        cls,
        store_url: str | os.PathLike[str],
        dataset: str,
        setting: str,
        horizon: int,
        memory_limit_bytes: int | None = None,
        allow_stale: bool = False,
    ) -> WindowStore:
        """Open (and load into memory when obs + text fit under ``memory_limit_bytes``).

        Windows built from upstream stages that changed since (``schemas.staleness``) are a
        ``StoreError`` unless ``allow_stale``; ``ws.stale`` lists what is stale either way.
        """
        reader = StoreReader(store_url)
        record, stale = _committed(reader, dataset, setting, horizon, allow_stale)
        tasks, actions = (reader.read_table(dataset, name) for name in ("tasks", "actions"))
        vocabulary = (tasks.num_rows, actions.num_rows)
        checked = open_windows(reader, dataset, setting, horizon, record, vocabulary)
        meta = WindowsMeta.of(checked.attrs, dataset, *vocabulary)
        labels = Labels(
            actions=checked.actions.astype(np.int64),
            task=checked.task.astype(np.int64),
            split=checked.split.astype(np.int8),
            action_descriptions=tuple(actions.column("description").to_pylist()),
            task_names=tuple(tasks.column("name").to_pylist()),
        )
        limit = _default_memory_limit() if memory_limit_bytes is None else memory_limit_bytes
        memory = _in_memory(checked, limit)
        norm = Norm(**{name: checked.norm.get(name, np.zeros(0, np.float32)) for name in NORMS})
        return cls(reader, meta, norm, labels, int(checked.obs.chunks[0]), memory, stale)

    @property
    def store_url(self) -> str:
        return self.reader.url

    @property
    def dataset(self) -> str:
        return self.meta.dataset

    @property
    def in_memory(self) -> bool:
        return bool(self._memory)

    def _handles(self) -> dict[str, Array]:
        """Zarr handles of this process (a forked or unpickled copy opens its own)."""
        if self._pid != os.getpid():
            names = ("obs", "text") if self.meta.text_encoder else ("obs",)
            path = self.group_path
            self._arrays = {n: self.reader.read_array(self.dataset, f"{path}/{n}") for n in names}
            self._pid = os.getpid()
        return self._arrays

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_arrays"], state["_pid"] = {}, None  # never share open handles across processes
        return state

    # -- what the windows are ------------------------------------------------------------
    def __len__(self) -> int:
        return self.meta.n_windows

    def split(self, name: str) -> np.ndarray:
        """int64 window indices of the ``train``, ``val`` or ``test`` split."""
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}: expected one of {', '.join(SPLITS)}")
        return np.flatnonzero(self.labels.split == SPLITS.index(name)).astype(np.int64)

    def transitions(self) -> np.ndarray:
        """int64 [A, A]: how often action b directly follows a in the train videos (the
        ``transitions`` stage; refused when missing or built on an older ingest)."""
        table = self._transitions()
        counts = np.zeros((self.meta.n_actions, self.meta.n_actions), np.int64)
        np.add.at(counts, (table["from_action"], table["to_action"]), table["count"])
        return counts

    def transition_order(self) -> np.ndarray:
        """int64 [A, A]: each pair's rank in the order the train videos first show it (the
        table's ``first_seen``; never-seen pairs rank last), KEPP's tie order."""
        table = self._transitions()
        order = np.full((self.meta.n_actions, self.meta.n_actions), np.iinfo(np.int64).max)
        order[table["from_action"], table["to_action"]] = table["first_seen"]
        return order

    def _transitions(self) -> dict[str, list[int]]:
        """The committed transitions table's columns, checked against the actions first (a
        negative id would index from the matrix's end, a negative count subtract an edge)."""
        command = f"clad-data transitions --dataset {self.dataset}"
        self.reader.require_fresh(self.dataset, stages.TRANSITIONS, command)
        table = self.reader.read_table(self.dataset, "transitions")
        path = self.reader.table_path(self.dataset, "transitions")
        check_transitions(table, self.meta.n_actions, path)
        return table.to_pydict()

    def states(self, name: str) -> np.ndarray:
        """float32 [A, 6, Dd]: ``states/<name>``, each action's 3 "before" and 3 "after"
        description features (the ``states:<name>`` stage, current with the ingest)."""
        command = f"clad-data states --dataset {self.dataset} --name {name} --from ..."
        self.reader.require_fresh(self.dataset, stages.states_stage(name), command)
        path = layout.states_array(name)
        handle = self.reader.read_array(self.dataset, path)
        check_chunks(self.reader, self.reader.path(self.dataset, path), handle, name, command)
        array = np.asarray(handle[:])
        want = (self.meta.n_actions, layout.STATE_ROWS)
        if array.ndim != 3 or array.shape[:2] != want or not np.isfinite(array).all():
            raise StoreError(
                self.reader.path(self.dataset, layout.states_array(name)),
                f"shape {list(array.shape)}: expected finite [{want[0]}, {want[1]}, Dd]",
                "states",
            )
        return array.astype(np.float32)

    def video_ids(self) -> np.ndarray:
        """The video of every window (to carve a validation split by video)."""
        if self._video_ids is None:
            name = layout.windows_table(self.meta.setting, self.meta.horizon)
            table = self.reader.read_table(self.dataset, name)
            self._video_ids = np.asarray(table.column("video_id").to_pylist(), dtype=object)
        return self._video_ids

    def action_descriptions(self) -> list[str]:
        return list(self.labels.action_descriptions)

    def task_names(self) -> list[str]:
        return list(self.labels.task_names)

    def action_text(self) -> np.ndarray | None:
        """float32 [A, Dt]: every action's text embedding, from the array N_s, N_g came from
        (``text/<encoder>``); None when the windows were materialised without text."""
        if self.meta.text_encoder is None:
            return None
        encoder = self.meta.text_encoder
        expect = Expect(
            (self.meta.n_actions, self.meta.text_dim), "f", "A actions, the windows' Dt",
            f"clad-data text --dataset {self.dataset}",
        )  # fmt: skip
        array = load_checked(self.reader, self.dataset, layout.text_array(encoder), expect, None)
        return array.astype(np.float32)

    # -- reading -------------------------------------------------------------------------
    def get(self, indices: np.ndarray) -> Batch:
        """The windows at ``indices`` (any order, repeats allowed), in one vectorised read."""
        idx = self._check(indices)
        if self.in_memory:
            # numpy fancy indexing copies on the calling thread; torch's index_select spreads
            # over the intra-op pool and, on a busy 2-core box, fell ~20x (to ~20k windows/s)
            obs, text = (self._memory[n][idx] for n in ("obs", "text"))
        else:
            unique, inverse = np.unique(idx, return_inverse=True)
            obs, text = (self._read_rows(n, unique)[inverse] for n in ("obs", "text"))
        return self._batch(idx, obs, text)

    def read(self, batches: Iterable[np.ndarray]) -> Iterator[Batch]:
        """The ``Batch`` of each array of window rows, in the order given.

        Streamed, each batch's chunks are read whole and the last ``BUFFER_CHUNKS`` kept, so
        batches in store order (validation) read every chunk once.
        """
        if self.in_memory:
            yield from (self.get(rows) for rows in batches)
            return
        cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for rows in batches:
            idx = self._check(rows)
            chunks = [int(c) for c in np.unique(idx // self.chunk)]
            for c in chunks:
                if c not in cache:
                    cache[c] = self._read_chunk(c)
            span = np.concatenate([np.arange(c * self.chunk, (c + 1) * self.chunk) for c in chunks])
            where = np.searchsorted(span, idx)  # a chunk's last rows may lie past the end: unused
            obs, text = (np.concatenate([cache[c][i] for c in chunks])[where] for i in (0, 1))
            yield self._batch(idx, obs, text)
            for c in [c for c in cache if c not in chunks][: max(0, len(cache) - BUFFER_CHUNKS)]:
                del cache[c]

    def _read_chunk(self, chunk: int) -> tuple[np.ndarray, np.ndarray]:
        """obs, text of every window of one chunk (text [n, 2, 0] when there is none)."""
        part = slice(chunk * self.chunk, (chunk + 1) * self.chunk)
        rows = np.arange(part.start, min(part.stop, self.meta.n_windows))
        return self._read_rows("obs", rows, part), self._read_rows("text", rows, part)

    def _read_rows(self, name: str, rows: np.ndarray, part: slice | None = None) -> np.ndarray:
        """``name`` of ``rows`` (sorted, unique), or of the contiguous ``part`` when given."""
        arrays = self._handles()
        if name not in arrays:
            return np.zeros((len(rows), 2, 0), np.float32)
        values = np.asarray(arrays[name][part] if part is not None else arrays[name].oindex[rows])
        where = self.reader.path(self.dataset, self.group_path, name)
        check_finite(values, where, name, rows)  # streamed: each chunk checked as it is read
        return values

    def _check(self, indices: np.ndarray) -> np.ndarray:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.meta.n_windows):
            raise IndexError(f"window index out of range [0, {self.meta.n_windows})")
        return idx

    def _batch(self, idx: np.ndarray, obs: np.ndarray, text: np.ndarray) -> Batch:
        """A Batch of rows ``idx`` given their obs and text."""
        return Batch(
            obs=torch.as_tensor(obs),
            text=torch.as_tensor(text),
            actions=torch.from_numpy(self.labels.actions[idx]),
            task=torch.from_numpy(self.labels.task[idx]),
            index=torch.from_numpy(np.array(idx, dtype=np.int64)),
        )


# -- opening -------------------------------------------------------------------------------
NORMS = ("obs_min", "obs_max", "text_min", "text_max")


def _committed(
    reader: StoreReader, dataset: str, setting: str, horizon: int, allow_stale: bool
) -> tuple[dict[str, Any], tuple[str, ...]]:
    """The record of the windows' materialise stage, and its broken upstream links."""
    stages = reader.committed(dataset)
    stage = materialise_stage(setting, horizon)
    where = reader.path(dataset, layout.MANIFEST)
    if stage not in stages:
        hint = (
            f"run clad-data windows --dataset {dataset} --setting {setting} "
            f"--T {horizon} after features import"
        )
        raise StoreError(where, f"no materialised windows: {hint}", stage)
    links = stale_links(stages, stage)
    if links and not allow_stale:
        more = f" (and {len(links) - 1} more)" if len(links) > 1 else ""
        raise StoreError(
            where,
            f"stale: {links[0]}{more}: re-run the stages clad-data validate names, "
            "or train anyway with --allow-stale",
            links[0].field,
        )
    return stages[stage], tuple(str(link) for link in links)


def _in_memory(checked: CheckedWindows, limit: int) -> dict[str, np.ndarray] | None:
    """obs and text loaded whole, when together they fit under ``limit`` bytes; else None."""
    text = checked.text
    if checked.obs.nbytes + (text.nbytes if text is not None else 0) > limit:
        return None
    empty = np.zeros((checked.attrs.n_windows, 2, 0), np.float32)
    return {
        "obs": _finite(checked.obs, f"{checked.where}/obs", "obs"),
        "text": _finite(text, f"{checked.where}/text", "text") if text is not None else empty,
    }


def _finite(array: Array, where: str, field: str) -> np.ndarray:
    """The whole float array, every value finite (checked once per open, not per batch)."""
    values = np.asarray(array[:])
    check_finite(values, where, field)
    return values
