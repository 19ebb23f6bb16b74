"""The one batch planner: which windows each training step and each validation pass reads.

A training step's batch is a pure function of (seed, stage, step) and the rank: epoch e of a stage
is a permutation seeded by ``(seed, stream of the stage, e)``, cut into global batches, and each
rank takes every ``world_size``-th window of the step's global batch. So a resumed run, or a run on
another number of ranks, sees the data it would have. Validation reads its windows in order, a
batch at a time; a store that does not fit in memory reads each chunk whole once
(``WindowStore.read``).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator

import numpy as np

from clad.config import ConfigError, RunConfig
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
        self._perm: tuple[tuple[int, int], np.ndarray] | None = None

    def rows(self, stage: str, step: int) -> np.ndarray:
        """int64 window rows of this rank's share of ``stage``'s batch at ``step``."""
        epoch, k = divmod(step, self.per_epoch)
        key = (stage_stream(stage), epoch)
        if self._perm is None or self._perm[0] != key:
            rng = np.random.default_rng([self.seed, *key])
            self._perm = (key, rng.permutation(len(self.indices)))
        chunk = self._perm[1][k * self.batch_size : (k + 1) * self.batch_size]
        return self.indices[chunk[self.ctx.rank :: self.ctx.world_size]]

    def __call__(self, stage: str, step: int) -> Batch:
        """This rank's batch of ``stage`` at ``step``, on the run's device."""
        return self.ws.get(self.rows(stage, step)).to(self.ctx.device)

    def in_order(self, indices: np.ndarray) -> Iterator[Batch]:
        """Validation: every window of ``indices`` in order, ``batch_size`` at a time (the last
        batch may be shorter), on the run's device. Every rank reads all of them."""
        for batch in self.ws.read(in_order(indices, self.batch_size)):
            yield batch.to(self.ctx.device)


def in_order(indices: np.ndarray, batch_size: int) -> list[np.ndarray]:
    """``indices`` cut into consecutive batches of ``batch_size`` (the last may be shorter)."""
    rows = np.asarray(indices, dtype=np.int64).reshape(-1)
    return [rows[i : i + batch_size] for i in range(0, len(rows), batch_size)]
