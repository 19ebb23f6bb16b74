"""Reading materialised windows for training: named ``Batch``es of obs, text, actions, task.

``WindowStore.open`` reads ``<store>/<dataset>/windows/<setting>_T<N>/`` (``schemas.layout``),
written by ``clad-data windows`` after the features import. The window tensors are loaded into
memory when they fit under a limit (a CrossTask tensor is ~135 MB, DESIGN section 8), and read
from Zarr otherwise: then epochs visit chunks in a shuffled order and shuffle windows within a
buffer of chunks, so every chunk is read whole, once per epoch.

Zarr handles are opened lazily in the process that reads and dropped when the store is pickled,
so ``make_loader`` (``clad.loader``, which plans the epochs) is safe with worker processes. This
module reads the store through ``schemas`` only; it does not import ``pipeline``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import fsspec
import numpy as np
import pyarrow.parquet as pq
import torch
import zarr
import zarr.storage

from clad.loader import BUFFER_CHUNKS, cut_batches, plan_buffers
from clad.loader import make_loader as make_loader  # re-exported: callers import it from here
from schemas import SCHEMA_VERSION, SPLITS, StoreError, layout
from schemas.staleness import parse_manifest, stale_links
from schemas.validate import validate_table


@dataclass(frozen=True)
class WindowsMeta:
    """What the window tensors are: sizes read from the store, never typed in."""

    dataset: str
    setting: str  # pdpp or kepp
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


@dataclass(frozen=True)
class Norm:
    """Per-dimension min / max over the train split (the VAE's [0, 1] scaling)."""

    obs_min: np.ndarray  # float32 [O]
    obs_max: np.ndarray  # float32 [O]
    text_min: np.ndarray  # float32 [Dt]
    text_max: np.ndarray  # float32 [Dt]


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

    def pin_memory(self) -> Batch:
        """Called by ``DataLoader(pin_memory=True)``."""
        return Batch(*(t.pin_memory() for t in self._tensors()))

    def _tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.obs, self.text, self.actions, self.task, self.index)


def _fs(store_url: str) -> tuple[Any, str]:
    return fsspec.core.url_to_fs(str(store_url))


def open_zarr_group(store_url: str, path: str):
    """The Zarr group at ``path`` under ``store_url``, read-only (local or any fsspec URL)."""
    fs, root = _fs(store_url)
    if "file" in fs.protocol:
        store = zarr.storage.LocalStore(root, read_only=True)
    else:
        store = zarr.storage.FsspecStore.from_url(str(store_url), read_only=True)
    return zarr.open_group(store, mode="r", path=path)


def _default_memory_limit() -> int:
    try:  # a quarter of physical memory leaves room for the model and the workers
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 4
    except (ValueError, OSError, AttributeError):
        return 4 << 30


class WindowStore:
    """The materialised windows of one dataset, setting and horizon."""

    def __init__(self, store_url: str, dataset: str, setting: str, horizon: int):
        self.store_url, self.dataset = str(store_url), dataset
        self.setting, self.horizon = setting, horizon
        self.group_path = f"{dataset}/{layout.window_group(setting, horizon)}"
        self._pid: int | None = None
        self._arrays: dict[str, Any] = {}
        self._memory: dict[str, np.ndarray] = {}
        self._tables: dict[str, Any] = {}
        self.stale: tuple[str, ...] = ()  # broken upstream links of these windows (when allowed)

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
        ws = cls(str(store_url), dataset, setting, horizon)
        digest = ws._committed_digest(allow_stale)
        group = ws._handles()["group"]
        if group.attrs.get("digest") != digest:
            raise StoreError(
                ws._where(), "arrays do not match the manifest: rerun clad-data windows"
            )
        version = group.attrs.get("schema_version")
        if version != SCHEMA_VERSION:
            raise StoreError(
                ws._where(),
                f"schema version {version}, expected {SCHEMA_VERSION}",
                "schema_version",
            )
        ws.meta = ws._read_meta(group, digest)
        ws.norm = ws._read_norm(group)
        ws.chunk = int(group["obs"].chunks[0])
        ws._actions = group["actions"][:].astype(np.int64)
        ws._task = group["task"][:].astype(np.int64)
        ws._split = group["split"][:]
        limit = _default_memory_limit() if memory_limit_bytes is None else memory_limit_bytes
        needed = group["obs"].nbytes + (group["text"].nbytes if "text" in group else 0)
        if needed <= limit:
            ws._memory = {name: ws._read_all(name) for name in ("obs", "text")}
        return ws

    @property
    def in_memory(self) -> bool:
        return bool(self._memory)

    # -- opening -------------------------------------------------------------------------
    def _where(self) -> str:
        return f"{self.store_url}/{self.group_path}"

    def _committed_digest(self, allow_stale: bool) -> str:
        fs, root = _fs(self.store_url)
        path = f"{root.rstrip('/')}/{self.dataset}/{layout.MANIFEST}"
        stage = f"materialise:{layout.windows_name(self.setting, self.horizon)}"
        if not fs.exists(root):
            raise StoreError(
                self.store_url, "no store here (a relative path is read from the current directory)"
            )
        if not fs.exists(path):
            raise StoreError(path, f"dataset {self.dataset!r} is not in this store", "dataset")
        stages = parse_manifest(fs.cat_file(path), path)
        if stage not in stages:
            hint = (
                f"run clad-data windows --dataset {self.dataset} --setting {self.setting} "
                f"--T {self.horizon} after features import"
            )
            raise StoreError(path, f"no materialised windows: {hint}", stage)
        links = stale_links(stages, stage)
        self.stale = tuple(str(link) for link in links)
        if links and not allow_stale:
            more = f" (and {len(links) - 1} more)" if len(links) > 1 else ""
            raise StoreError(
                path,
                f"stale: {links[0]}{more}: re-run the stages clad-data validate names, "
                "or train anyway with --allow-stale",
                links[0].field,
            )
        return stages[stage]["digest"]

    def _handles(self) -> dict[str, Any]:
        """Zarr handles of this process (a forked or unpickled copy opens its own)."""
        if self._pid != os.getpid():
            try:
                group = open_zarr_group(self.store_url, self.group_path)
            except FileNotFoundError as exc:  # zarr's GroupNotFoundError is one
                raise StoreError(
                    self._where(), "no window arrays: rerun clad-data windows"
                ) from exc
            self._arrays = {"group": group, **{n: group[n] for n in ("obs", "text") if n in group}}
            self._pid = os.getpid()
        return self._arrays

    def _read_meta(self, group, digest: str) -> WindowsMeta:
        a = group.attrs
        return WindowsMeta(
            dataset=self.dataset,
            setting=a["setting"],
            horizon=int(a["horizon"]),
            m_frames=int(a["m_frames"]),
            n_tasks=self._table("tasks").num_rows,
            n_actions=self._table("actions").num_rows,
            obs_dim=int(a["obs_dim"]),
            text_dim=int(a["text_dim"] or 0),
            text_encoder=a["text_encoder"],
            n_windows=int(a["n_windows"]),
            schema_version=a["schema_version"],
            digest=digest,
        )

    def _read_norm(self, group) -> Norm:
        def read(name: str, dim: int) -> np.ndarray:
            return group[name][:] if name in group else np.zeros(dim, np.float32)

        dt = self.meta.text_dim
        return Norm(
            read("obs_min", 0), read("obs_max", 0), read("text_min", dt), read("text_max", dt)
        )

    def _table(self, name: str):
        if name not in self._tables:
            fs, root = _fs(self.store_url)
            path = f"{root.rstrip('/')}/{layout.table_path(self.dataset, name)}"
            if not fs.exists(path):
                raise StoreError(path, f"no table {name!r}: run clad-data ingest first")
            self._tables[name] = pq.read_table(path, filesystem=fs)
            validate_table(self._tables[name], name, path, self.dataset)
        return self._tables[name]

    def _read_all(self, name: str) -> np.ndarray:
        arrays = self._handles()
        if name in arrays:
            return arrays[name][:]
        return np.zeros((self.meta.n_windows, 2, 0), np.float32)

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
        return np.flatnonzero(self._split == SPLITS.index(name)).astype(np.int64)

    def video_ids(self) -> np.ndarray:
        """The video of every window (to carve a validation split by video)."""
        table = layout.windows_table(self.setting, self.horizon)
        return np.asarray(self._table(table).column("video_id").to_pylist(), dtype=object)

    def action_descriptions(self) -> list[str]:
        return self._table("actions").column("description").to_pylist()

    def task_names(self) -> list[str]:
        return self._table("tasks").column("name").to_pylist()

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
        arrays, part = self._handles(), slice(chunk * self.chunk, (chunk + 1) * self.chunk)
        obs = arrays["obs"][part]
        text = arrays["text"][part] if "text" in arrays else np.zeros((len(obs), 2, 0), np.float32)
        return obs, text

    def batches(
        self,
        indices: np.ndarray,
        batch_size: int,
        shuffle: bool,
        seed: int,
        drop_last: bool = False,
        buffer_chunks: int = BUFFER_CHUNKS,
    ) -> Iterator[Batch]:
        """One epoch over ``indices``; in streamed mode each chunk is read once, whole."""
        rng = np.random.default_rng(seed)
        buffers = plan_buffers(self._check(indices), self.chunk, shuffle, rng, buffer_chunks)
        if self.in_memory:
            for rows in cut_batches(buffers, batch_size, drop_last):
                yield self.get(rows)
            return
        yield from self._streamed(buffers, batch_size, drop_last)

    def _streamed(
        self, buffers: list[np.ndarray], batch_size: int, drop_last: bool
    ) -> Iterator[Batch]:
        """Read each buffer's chunks whole; windows left over carry into the next buffer."""
        rows, (obs, text) = np.zeros(0, np.int64), self._empty()
        for buffer in buffers:
            more_obs, more_text = self._read_chunks(buffer)
            rows = np.concatenate([rows, buffer])
            obs, text = np.concatenate([obs, more_obs]), np.concatenate([text, more_text])
            while len(rows) >= batch_size:
                yield self._batch(rows[:batch_size], obs[:batch_size], text[:batch_size])
                rows, obs, text = rows[batch_size:], obs[batch_size:], text[batch_size:]
        if len(rows) and not drop_last:
            yield self._batch(rows, obs, text)

    def _empty(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.zeros((0, 2, self.meta.obs_dim), np.float32),
            np.zeros((0, 2, self.meta.text_dim), np.float32),
        )

    def _read_chunks(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs, text of ``rows`` (in that order), reading the chunks that hold them whole."""
        chunks = np.unique(rows // self.chunk)
        span = np.concatenate([np.arange(c * self.chunk, (c + 1) * self.chunk) for c in chunks])
        span = span[span < self.meta.n_windows]
        where = np.searchsorted(span, rows)
        return tuple(self._read_rows(n, span, whole_chunks=chunks)[where] for n in ("obs", "text"))

    def _read_rows(
        self, name: str, rows: np.ndarray, whole_chunks: np.ndarray | None = None
    ) -> np.ndarray:
        arrays = self._handles()
        if name not in arrays:
            return np.zeros((len(rows), 2, 0), np.float32)
        if whole_chunks is None:
            return arrays[name].oindex[rows]
        parts = [arrays[name][c * self.chunk : (c + 1) * self.chunk] for c in whole_chunks]
        return np.concatenate(parts)

    def _check(self, indices: np.ndarray) -> np.ndarray:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.meta.n_windows):
            raise IndexError(f"window index out of range [0, {self.meta.n_windows})")
        return idx

    def _batch(self, idx: np.ndarray, obs, text) -> Batch:
        """A Batch of rows ``idx`` given their obs and text (numpy arrays or tensors)."""
        return Batch(
            obs=torch.as_tensor(obs),
            text=torch.as_tensor(text),
            actions=torch.from_numpy(self._actions[idx]),
            task=torch.from_numpy(self._task[idx]),
            index=torch.from_numpy(np.array(idx, dtype=np.int64)),
        )
