"""The constants of the toy stores the builders write (data, importable by the tests)."""

from __future__ import annotations

DATASET = "toy"
DIM = 8  # feature dimension D
N_ACTIONS = 5
TEXT_DIM = 6
# the six videos of the toy store: their lengths in frames and their splits (4 train, 1 val, 1 test)
LENGTHS = [20, 25, 30, 35, 40, 45]
SPLITS = ["train", "train", "val", "train", "test", "train"]
PER_VIDEO = 12  # windows per video of ``build_store``: 12 test windows per horizon
