"""Embedding SCHEMA's state descriptions: released rows, or MiniLM over the texts.

Both embedders work per task-step (a (task, step) of the store, ``TaskStep``) and average the
task-steps of each action (``average_by_action``), so an action that merged several task-steps
(CrossTask's 105 of 133) gets the mean of theirs and any other action its own row unchanged.
Each entry is float32 [6, D]: rows 0-2 the 3 "before" descriptions, rows 3-5 the 3 "after".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.encoders.text.base import MiniLMEncoder, TextConfig
from pipeline.files.descriptors import Descriptor, Key, read_row_index, read_state_features
from pipeline.store import hash_files
from schemas import InputError, layout


@dataclass(frozen=True)
class TaskStep:
    """One (task, step) of the store: a part of action ``action``."""

    action: int
    task: int
    key: Key  # match keys of the task name and the action description
    label: str  # "<Task name>_<step name>" as the store spells them


def average_by_action(
    per_step: np.ndarray, steps: Sequence[TaskStep], n_actions: int
) -> np.ndarray:
    """float [S, 6, D], row s for ``steps[s]`` -> float32 [A, 6, D]: the mean over each
    action's task-steps (zeros for an action with none)."""
    actions = np.array([s.action for s in steps], dtype=np.int64)
    total = np.zeros((n_actions, *per_step.shape[1:]), dtype=np.float64)
    np.add.at(total, actions, per_step.astype(np.float64))
    counts = np.bincount(actions, minlength=n_actions).reshape(-1, 1, 1)
    return (total / np.maximum(counts, 1)).astype(np.float32)


class ImportedStates:
    """The released embeddings: rows in the store's action order, or by an index of task-steps
    (CrossTask's ``crosstask_idices.json``)."""

    def __init__(self, features: Path, indices: Path | None):
        self.features, self.indices = Path(features), indices
        self.source = f"imported from {self.features.name}"

    def inputs(self) -> dict[str, str]:
        return {**file_hashes("features", self.features), **file_hashes("indices", self.indices)}

    def embed(
        self, steps: Sequence[TaskStep], matched: Sequence[Descriptor], n_actions: int
    ) -> np.ndarray:
        """float32 [A, 6, D] (``matched``, the texts, are not read: the rows are given)."""
        rows = read_state_features(self.features)
        if self.indices is None:
            if len(rows) != n_actions:
                raise InputError(
                    self.features,
                    f"{len(rows)} rows for the store's {n_actions} actions (rows that follow "
                    "another vocabulary need --indices, as CrossTask's 133 task-steps do)",
                    "features",
                )
            return rows
        index = read_row_index(self.indices, len(rows))
        missing = next((s for s in steps if s.key not in index), None)
        if missing is not None:
            raise InputError(
                self.indices,
                f"no row for action {missing.action} of the store",
                f"key 'action_idx.{missing.label}'",
            )
        return average_by_action(rows[[index[s.key] for s in steps]], steps, n_actions)


class MiniLMStates:
    """MiniLM over the texts as SCHEMA embeds them ("before ..." x 3, "after ..." x 3)."""

    def __init__(self, dataset: str, batch_size: int, device: str):
        config = TextConfig(dataset=dataset, encoder="minilm", batch_size=batch_size, device=device)
        self.encoder = MiniLMEncoder(config)
        self.source = self.encoder.source

    def inputs(self) -> dict[str, str]:
        return self.encoder.inputs()

    def embed(
        self, steps: Sequence[TaskStep], matched: Sequence[Descriptor], n_actions: int
    ) -> np.ndarray:
        """float32 [A, 6, 384]: each task-step's 6 prompts embedded, averaged per action."""
        prompts = [p for d in matched for p in d.prompts()]
        emb = np.asarray(self.encoder.encode(prompts), dtype=np.float32)
        per_step = emb.reshape(len(matched), layout.STATE_ROWS, -1)
        return average_by_action(per_step, steps, n_actions)


def file_hashes(role: str, path: Path | None) -> dict[str, str]:
    """``{"<role>/<file name>": sha256}`` for the stage digest (nothing for no file)."""
    if path is None:
        return {}
    if not Path(path).is_file():
        raise InputError(path, "file not found", role)
    return {f"{role}/{Path(k).name}": v for k, v in hash_files([path]).items()}
