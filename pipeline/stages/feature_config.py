"""The settings of one ``features import`` run and what it did (``features_import``).

Apart from the stage, so that its halves (``feature_scan``, ``feature_units``) take the settings
without importing the stage that drives them. Details: docs/data.md#features.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.distributed import SchedulerConfig
from pipeline.files.feature_steps import StepsReport


@dataclass(frozen=True)
class ImportConfig:
    """Settings of one ``features import`` run (``params()`` goes into the manifest)."""

    dataset: str
    source: Path  # directory holding <feature_stem>.npy or .npz per video
    dim: int | None = None  # expected feature dim; None: the first file's
    chunk_frames: int = 128  # rows per inner chunk (what one random window read fetches)
    shard_frames: int = 16384  # rows per shard object (32 MiB at D=512); a multiple of the chunk
    files_per_task: int = 64  # files per scan task
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    allow_missing: bool = False  # import although some videos have no file (else an error)
    force: bool = False  # rewrite even when up to date (e.g. after validate found a bad shard)

    def __post_init__(self) -> None:
        if self.chunk_frames < 1 or self.shard_frames % self.chunk_frames:
            raise ValueError(
                f"shard_frames {self.shard_frames} must be a multiple of chunk_frames "
                f"{self.chunk_frames}"
            )

    def params(self) -> dict[str, Any]:
        return {
            "dim": self.dim,
            "chunk_frames": self.chunk_frames,
            "shard_frames": self.shard_frames,
        }


@dataclass(frozen=True)
class ImportResult:
    """What an import did; ``report`` is also stored in the manifest entry."""

    dataset: str
    n_videos: int
    with_features: int
    total_frames: int
    dim: int
    missing: tuple[str, ...]  # video ids without a feature file (empty offset range)
    steps: StepsReport  # steps taken from files, and where they disagree with the csvs
    skipped: bool = False  # the stage was already up to date: nothing written
    resumed_units: int = 0  # shards found complete from an interrupted run
    written_units: int = 0
