"""The store's windows as a ``torch.utils.data.Dataset``, for a model of one's own.

:class:`WindowDataset` is a thin view over :class:`clad.data.windows.WindowStore` (the one reader:
no second way to open a store): one split's windows, each item a :class:`WindowItem` of named
tensors, which PyTorch's default ``collate`` stacks into a dict of batched tensors. The raw arrays
(:meth:`WindowDataset.arrays`), the train split's min-max normalisation (:attr:`WindowDataset.norm`)
and the sizes read from the store (:attr:`WindowDataset.meta`) are there for whatever the
``Dataset`` interface does not cover. The README's "Use the store from your own model" shows it
at work (tests/clad/test_data_api.py runs that example).
"""

from __future__ import annotations

import os
from typing import TypedDict

import numpy as np
import torch
from torch.utils.data import Dataset

from clad.data.windows import Norm, WindowsMeta, WindowStore
from schemas import SPLITS


class WindowItem(TypedDict):
    """One window as named tensors; a ``DataLoader`` batch has the same keys with a leading B."""

    obs_start: torch.Tensor  # float32 [O]: the start observation o_s (M frames of D features)
    obs_goal: torch.Tensor  # float32 [O]: the goal observation o_g
    text_start: torch.Tensor  # float32 [Dt]: the start state's description, embedded (N_s)
    text_goal: torch.Tensor  # float32 [Dt]: the goal state's (N_g); Dt = 0 without text
    actions: torch.Tensor  # int64 [T]: the ground-truth plan a_1..a_T
    task: torch.Tensor  # int64 []: the task c
    index: torch.Tensor  # int64 []: the window's row in the store


class WindowDataset(Dataset[WindowItem]):
    """The ``split`` windows of ``dataset`` at ``setting`` and horizon ``T`` in ``store``.

    ``split`` is one of :data:`schemas.SPLITS` (``train``, ``val``, ``test``): the store's own
    split (clad-train carves its validation from the train videos instead:
    ``clad.data.splits``). ``normalize`` scales obs and text to [0, 1] with the train split's
    per-dimension min / max, as CLAD's VAE reads them. A missing store, dataset or horizon is a
    ``schemas.StoreError`` naming what to run.
    """

    def __init__(
        self,
        store: str | os.PathLike[str],
        dataset: str,
        setting: str,
        T: int,  # noqa: N803 - the paper's name for the horizon, as --T spells it
        split: str = "train",
        *,
        normalize: bool = False,
        allow_stale: bool = False,
    ):
        if split not in SPLITS:
            raise ValueError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
        self.windows = WindowStore.open(store, dataset, setting, T, allow_stale=allow_stale)
        self.split, self.normalize = split, normalize
        self.indices = self.windows.split(split)  # int64 [N]: rows of the store

    @property
    def meta(self) -> WindowsMeta:
        """Sizes read from the store: ``n_actions`` (A), ``n_tasks`` (C), ``obs_dim``, ..."""
        return self.windows.meta

    @property
    def norm(self) -> Norm:
        """The train split's per-dimension ``obs_min`` / ``obs_max`` / ``text_min`` / ``text_max``."""
        return self.windows.norm

    @property
    def action_names(self) -> list[str]:
        """[A]: every action's description, indexed as ``actions`` holds them."""
        return self.windows.action_descriptions()

    @property
    def task_names(self) -> list[str]:
        """[C]: every task's name, indexed as ``task`` holds them."""
        return self.windows.task_names()

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> WindowItem:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} of a {self.split} split of {len(self)}")
        batch = self.windows.get(self.indices[i : i + 1] if i >= 0 else self.indices[[i]])
        obs, text = self._scaled(batch.obs[0], batch.text[0])
        return WindowItem(
            obs_start=obs[0],
            obs_goal=obs[1],
            text_start=text[0],
            text_goal=text[1],
            actions=batch.actions[0],
            task=batch.task[0],
            index=batch.index[0],
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The whole split as numpy arrays: ``obs`` float32 [N, 2, O] and ``text`` [N, 2, Dt]
        (start, goal; normalised when the dataset is), ``actions`` int64 [N, T], ``task`` [N],
        ``index`` [N]."""
        batch = self.windows.get(self.indices)
        obs, text = self._scaled(batch.obs, batch.text)
        return {
            "obs": obs.numpy(),
            "text": text.numpy(),
            "actions": batch.actions.numpy(),
            "task": batch.task.numpy(),
            "index": batch.index.numpy(),
        }

    def _scaled(self, obs: torch.Tensor, text: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.normalize:
            return obs, text
        norm = self.norm
        return _min_max(obs, norm.obs_min, norm.obs_max), _min_max(
            text, norm.text_min, norm.text_max
        )


def _min_max(x: torch.Tensor, low: np.ndarray, high: np.ndarray) -> torch.Tensor:
    """``x`` scaled per dimension to [0, 1] by the train split's range, as CLAD's VAE scales its
    input (``clad.planners.clad.vae``): a constant dimension is 0, test values are clamped."""
    lo, span = torch.from_numpy(low), torch.from_numpy(high - low)
    scale = torch.where(span > 1e-6, 1.0 / span.clamp(min=1e-6), 0.0)
    return ((x - lo) * scale).clamp(0.0, 1.0)
