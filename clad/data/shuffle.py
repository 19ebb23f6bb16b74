"""A chunk-level shuffle with a bounded shuffle buffer, for training from a streamed store.

A full permutation reads a streamed store at random: every batch of 256 windows touches as many
chunks, and an epoch reads each chunk ~256 times (``benchmarks/store_read.py`` measured 0.05× the
in-order stream). As webdataset and LitData do, ``train.shuffle_buffer = N`` instead orders an
epoch's windows in two steps, both seeded by (seed, stage stream, epoch):

1. the chunks holding the epoch's windows are permuted: the *read order* is chunk after chunk,
   each chunk's windows in store order (positions i = 0 .. W-1);
2. window i gets the key ``i + N * u_i`` (u_i uniform in [0, 1)); the epoch is sorted by key.

What that guarantees (``tests/clad/test_shuffle.py``): every window exactly once per epoch; the
same seed gives the same order and another seed another one; a window's place in the epoch is
within N - 1 of its place in the read order (a window j <= i - N has key < i, one j >= i + N has
key >= i + N), so windows further apart than N in the read order never swap, and two at distance
d < N swap with probability (N - d)^2 / (2 N^2). N = 1 keeps the read order (the chunks shuffled,
not the windows). A reader may emit a window once it has read every position up to its key
(later ones have larger keys), so ``ChunkStream`` holds the windows of at most N + one chunk + one
batch consecutive read positions, whole chunks each.

``ChunkStream`` reads the chunks whole and in order on a background thread, a few batches ahead
of the training step; started at a batch k > 0 (a resumed run) it reads only the chunks that
still hold windows of batches k and later, and yields exactly the batches an uninterrupted
epoch would have.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from clad.data.windows import Batch, WindowStore

PREFETCH = 4  # batches read ahead of the training step


@dataclass(frozen=True)
class EpochOrder:
    """One epoch's windows in the order training reads them, and where each is in the read
    order: ``rows[r]`` is read at position ``position[r]``, in chunk ``chunks[k]`` whose
    windows are at positions ``starts[k] .. starts[k + 1] - 1``."""

    rows: np.ndarray  # int64 [W]: window rows, the epoch's order
    position: np.ndarray  # int64 [W]: each one's position in the read order
    chunks: np.ndarray  # int64 [K]: chunk ids in read order
    starts: np.ndarray  # int64 [K + 1]: first read position of each chunk; W last


def chunk_order(
    indices: np.ndarray, chunk: int, buffer: int, rng: np.random.Generator
) -> EpochOrder:
    """The epoch order of ``indices`` (window rows) for chunks of ``chunk`` windows and a
    shuffle buffer of ``buffer`` >= 1 windows (the module's docstring says what it guarantees)."""
    rows = np.sort(np.asarray(indices, dtype=np.int64))
    ids, counts = np.unique(rows // chunk, return_counts=True)
    perm = rng.permutation(len(ids))
    starts_sorted = np.concatenate([[0], np.cumsum(counts)])
    # the read order: chunk perm[0]'s rows, then perm[1]'s, ...
    read = np.concatenate([rows[starts_sorted[c] : starts_sorted[c + 1]] for c in perm] or [rows])
    keys = np.arange(len(read)) + buffer * rng.random(len(read))
    position = np.argsort(keys, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts[perm])]).astype(np.int64)
    return EpochOrder(read[position], position.astype(np.int64), ids[perm], starts)


class ChunkStream:
    """The batches ``start``, ``start + 1``, ... of an epoch, read in the background.

    Global batch k is ``order.rows[k * batch_size : (k + 1) * batch_size]``; this rank yields
    every ``world_size``-th window of it from ``rank`` (the loop's DDP share). A chunk is read
    whole when the next batch needs it and dropped when its last window of the epoch was
    yielded. ``close`` stops the thread (a stream left unfinished: a stage's end, a seek).
    """

    def __init__(
        self,
        ws: WindowStore,
        order: EpochOrder,
        batch_size: int,
        n_batches: int,
        start: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ):
        self.ws, self.order, self.batch_size = ws, order, batch_size
        self.share = slice(rank, None, world_size)
        self.next = start  # the batch the next ``__next__`` returns
        self.end = n_batches
        self._queue: queue.Queue[Batch | BaseException | None] = queue.Queue(PREFETCH)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._produce, name="clad-chunk-stream")
        self._thread.daemon = True  # never keeps a finished or killed run alive
        self._thread.start()

    def __iter__(self) -> Iterator[Batch]:
        return self

    def __next__(self) -> Batch:
        if self.next >= self.end:
            raise StopIteration
        item = self._queue.get()
        if isinstance(item, BaseException):
            self.close()
            raise item
        assert item is not None  # the producer sends None only after the last batch
        self.next += 1
        return item

    def close(self) -> None:
        self._stop.set()
        while self._thread.is_alive():
            try:  # unblock a producer waiting on a full queue
                self._queue.get_nowait()
            except queue.Empty:
                self._thread.join(0.05)

    # -- the background thread -----------------------------------------------------------
    def _produce(self) -> None:
        try:
            self._read_batches()
        except BaseException as error:  # handed to the training thread, which raises it
            self._put(error)

    def _put(self, item: Batch | BaseException | None) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _read_batches(self) -> None:
        order, size = self.order, self.batch_size
        lo, hi = self.next * size, self.end * size
        # epoch windows still to yield, per chunk (in read order): a chunk with none is not read
        chunk_of = np.searchsorted(order.starts, order.position, side="right") - 1
        left = np.bincount(chunk_of[lo:hi], minlength=len(order.chunks))
        held: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # read-order index -> obs, text
        read_to = 0  # chunks up to this read-order index have been read (or skipped)
        for k in range(self.next, self.end):
            ranks = slice(k * size, (k + 1) * size)
            last = int(chunk_of[ranks].max())
            for c in range(read_to, last + 1):
                if left[c]:
                    held[c] = self.ws._read_chunk(int(order.chunks[c]))
            read_to = max(read_to, last + 1)
            mine = np.arange(ranks.start, ranks.stop)[self.share]
            if not self._put(self._gather(mine, chunk_of[mine], held)):
                return
            np.subtract.at(left, chunk_of[ranks], 1)
            for c in [c for c in held if not left[c]]:
                del held[c]
        self._put(None)

    def _gather(
        self, ranks: np.ndarray, chunks: np.ndarray, held: dict[int, tuple[np.ndarray, np.ndarray]]
    ) -> Batch:
        """The Batch of epoch ranks ``ranks`` (in chunks ``chunks``, read-order indices)."""
        rows = self.order.rows[ranks]
        local = rows - self.order.chunks[chunks] * self.ws.chunk
        first = next(iter(held.values()))
        obs = np.empty((len(rows), *first[0].shape[1:]), first[0].dtype)
        text = np.empty((len(rows), *first[1].shape[1:]), first[1].dtype)
        for c in np.unique(chunks):
            mask = chunks == c
            obs[mask], text[mask] = (part[local[mask]] for part in held[int(c)])
        return self.ws._batch(rows, obs, text)
