"""Epoch planning and the DataLoader over a ``clad.data.WindowStore``.

An epoch is planned as *buffers*: in shuffled order, the windows of a few chunks at a time (chunks
in a random order, windows shuffled within a buffer), so a streamed store reads every chunk whole,
once per epoch; the buffers are then cut into batches. ``make_loader`` hands whole batches of
window indices to its workers, and each worker reads them with its own Zarr handles.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from clad.data import Batch, WindowStore

BUFFER_CHUNKS = 8  # chunks shuffled together in streamed mode


def plan_buffers(
    indices: np.ndarray,
    chunk: int,
    shuffle: bool,
    rng: np.random.Generator,
    buffer_chunks: int = BUFFER_CHUNKS,
) -> list[np.ndarray]:
    """The epoch's order, as buffers of the windows of at most ``buffer_chunks`` chunks each.

    Shuffled: chunks in a random order, windows shuffled within each buffer; in order:
    ``indices`` as given, cut every ``buffer_chunks * chunk`` windows.
    """
    if not shuffle:
        step = buffer_chunks * chunk
        return [indices[i : i + step] for i in range(0, len(indices), step)]
    owners = indices // chunk
    chunks = rng.permutation(np.unique(owners))
    buffers = []
    for i in range(0, len(chunks), buffer_chunks):
        rows = indices[np.isin(owners, chunks[i : i + buffer_chunks])]
        buffers.append(rng.permutation(rows))
    return buffers


def cut_batches(buffers: list[np.ndarray], batch_size: int, drop_last: bool) -> list[np.ndarray]:
    """Consecutive batches of ``batch_size`` over the concatenated buffers."""
    order = np.concatenate(buffers) if buffers else np.zeros(0, np.int64)
    stop = len(order) - len(order) % batch_size if drop_last else len(order)
    return [order[i : min(i + batch_size, stop)] for i in range(0, stop, batch_size)]


class _WindowDataset(torch.utils.data.Dataset):
    """Item = one batch: the sampler hands over an array of window indices."""

    def __init__(self, ws: WindowStore):
        self.ws = ws

    def __getitem__(self, rows: np.ndarray) -> Batch:
        return self.ws.get(rows)

    def __len__(self) -> int:
        return len(self.ws)


class EpochBatchSampler(torch.utils.data.Sampler):
    """Batches of window indices, reshuffled each epoch from ``(seed, epoch)``."""

    def __init__(
        self, indices, batch_size: int, shuffle: bool, seed: int, chunk: int, drop_last: bool
    ):
        self.indices = np.asarray(indices, dtype=np.int64)
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed
        self.chunk, self.drop_last = chunk, drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[np.ndarray]:
        # planned eagerly: the loader may create several iterators per epoch
        rng = np.random.default_rng([self.seed, self.epoch])
        buffers = plan_buffers(self.indices, self.chunk, self.shuffle, rng)
        return iter(cut_batches(buffers, self.batch_size, self.drop_last))

    def __len__(self) -> int:
        n, b = len(self.indices), self.batch_size
        return n // b if self.drop_last else -(-n // b)


class EpochLoader(torch.utils.data.DataLoader):
    """A DataLoader whose every pass is the next epoch of its ``EpochBatchSampler``."""

    def __iter__(self):
        iterator = super().__iter__()  # the sampler's plan for this epoch is made here
        self.sampler.set_epoch(self.sampler.epoch + 1)
        return iterator


def _identity(batch: Batch) -> Batch:
    return batch


def make_loader(
    ws: WindowStore,
    indices: np.ndarray,
    batch_size: int,
    shuffle: bool,
    seed: int,
    num_workers: int = 0,
    drop_last: bool = False,
    pin_memory: bool = False,
) -> EpochLoader:
    """A DataLoader yielding ``Batch``es; each worker reads whole batches with its own handles.

    Epoch e is shuffled from ``(seed, e)``; ``loader.sampler.set_epoch(e)`` resumes at epoch e.
    """
    sampler = EpochBatchSampler(indices, batch_size, shuffle, seed, ws.chunk, drop_last)
    return EpochLoader(
        _WindowDataset(ws),
        batch_size=None,  # the sampler's items are whole batches
        sampler=sampler,
        collate_fn=_identity,
        num_workers=num_workers,
        pin_memory=pin_memory,
    )
