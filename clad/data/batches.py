"""The one batch planner: which windows each training step and each validation pass reads.

A training step's batch is a pure function of (seed, stage, step) and the rank: epoch e of a stage
is an order seeded by ``(seed, stream of the stage, e)``, cut into global batches, and each
rank takes every ``world_size``-th window of the step's global batch. So a resumed run, or a run on
another number of ranks, sees the data it would have. The order is a uniform permutation
(``train.shuffle_buffer = 0``) or, for stores that do not fit in memory, a chunk-level shuffle
with a buffer of that many windows (``clad.data.shuffle``), read whole chunk after chunk on a
background thread. Validation reads its windows in order, a batch at a time; a store that does not
fit in memory reads each chunk whole once (``WindowStore.read``).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator

import numpy as np

from clad.config import ConfigError, RunConfig
from clad.data.shuffle import ChunkStream, EpochOrder, chunk_order
from clad.data.windows import Batch, WindowStore
from clad.training import ddp

# the batch streams of the first planners' stages: part of every run's data order, never renumber
_STREAMS = {"vae": 0, "classifier": 1, "diffusion": 2}


def stage_stream(stage: str) -> int:
    """The RNG stream of a stage's batches: 0, 1, 2 for the first three, else from its name."""
    return _STREAMS.get(stage, len(_STREAMS) + zlib.crc32(stage.encode()))


class StepBatches:
    """The batch of a step: a seeded permutation per epoch, this rank's share of it."""

    def __init__(
        self, ws: WindowStore, indices: np.ndarray, config: RunConfig, ctx: ddp.DistContext
    ):
        self.ws, self.indices, self.ctx = ws, np.asarray(indices), ctx
        self.batch_size = min(config.train.batch_size, len(self.indices))
        if self.batch_size < ctx.world_size:  # a rank with no windows has no loss to reduce
            raise ConfigError(
                f"train.batch_size: {self.batch_size} windows a step for {ctx.world_size} ranks"
            )
        self.per_epoch = max(1, len(self.indices) // self.batch_size)
        self.seed = config.train.seed
        self.buffer = config.train.shuffle_buffer  # 0: a uniform permutation per epoch
        self._order: tuple[tuple[int, int], np.ndarray, EpochOrder | None] | None = None
        self._stream: tuple[tuple[int, int], ChunkStream] | None = None

    def rows(self, stage: str, step: int) -> np.ndarray:
        """int64 window rows of this rank's share of ``stage``'s batch at ``step``."""
        epoch, k = divmod(step, self.per_epoch)
        rows = self._epoch((stage_stream(stage), epoch))[0]
        chunk = rows[k * self.batch_size : (k + 1) * self.batch_size]
        return chunk[self.ctx.rank :: self.ctx.world_size]

    def _epoch(self, key: tuple[int, int]) -> tuple[np.ndarray, EpochOrder | None]:
        """The window rows of epoch ``key`` = (stream, epoch) in order, and the chunk order
        they come from when shuffled by chunks."""
        if self._order is None or self._order[0] != key:
            rng = np.random.default_rng([self.seed, *key])
            if self.buffer:
                order = chunk_order(self.indices, self.ws.chunk, self.buffer, rng)
                self._order = (key, order.rows, order)
            else:  # the draw every run before shuffle_buffer made: never change it
                self._order = (key, self.indices[rng.permutation(len(self.indices))], None)
        return self._order[1], self._order[2]

    def state(self, stage: str, step: int) -> dict[str, int | str]:
        """Where ``stage``'s data order is after ``step`` steps: what a checkpoint records to
        resume mid-epoch (the order itself is recomputed from it)."""
        epoch, k = divmod(step, self.per_epoch)
        return {
            "order": "chunks" if self.buffer else "permutation",
            "seed": self.seed,
            "stream": stage_stream(stage),
            "epoch": epoch,
            "batch": k,
            "batches_per_epoch": self.per_epoch,
            "shuffle_buffer": self.buffer,
        }

    def __call__(self, stage: str, step: int) -> Batch:
        """This rank's batch of ``stage`` at ``step``, on the run's device."""
        if self.buffer and not self.ws.in_memory:
            return self._streamed(stage, step).to(self.ctx.device)
        return self.ws.get(self.rows(stage, step)).to(self.ctx.device)

    def _streamed(self, stage: str, step: int) -> Batch:
        """The batch from this epoch's ``ChunkStream``, opened (again) at ``step``'s batch when
        the steps asked for are not consecutive (a resumed run, a new stage or epoch)."""
        epoch, k = divmod(step, self.per_epoch)
        key = (stage_stream(stage), epoch)
        if self._stream is None or self._stream[0] != key or self._stream[1].next != k:
            self.close()
            order = self._epoch(key)[1]
            assert order is not None  # buffer > 0
            ctx = self.ctx
            stream = ChunkStream(
                self.ws, order, self.batch_size, self.per_epoch, k, ctx.rank, ctx.world_size
            )
            self._stream = (key, stream)
        return next(self._stream[1])

    def close(self) -> None:
        """Stop the background reader, if one runs."""
        if self._stream is not None:
            self._stream[1].close()
            self._stream = None

    def in_order(self, indices: np.ndarray) -> Iterator[Batch]:
        """Validation: every window of ``indices`` in order, ``batch_size`` at a time (the last
        batch may be shorter), on the run's device. Every rank reads all of them."""
        for batch in self.ws.read(in_order(indices, self.batch_size)):
            yield batch.to(self.ctx.device)


def in_order(indices: np.ndarray, batch_size: int) -> list[np.ndarray]:
    """``indices`` cut into consecutive batches of ``batch_size`` (the last may be shorter)."""
    rows = np.asarray(indices, dtype=np.int64).reshape(-1)
    return [rows[i : i + batch_size] for i in range(0, len(rows), batch_size)]
