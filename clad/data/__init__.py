"""The store's windows, for clad's planners and for a model of one's own.

The public data API (README: "Use the store from your own model"):

- :class:`WindowDataset`: a ``torch.utils.data.Dataset`` of one split's windows, each a
  :class:`WindowItem` of named tensors; ``.arrays()`` (the raw arrays), ``.norm`` (the train
  min-max), ``.meta`` (sizes), ``.action_names``, ``.task_names``;
- :data:`SPLITS`: the split names (``train``, ``val``, ``test``);
- :func:`plan_metrics` (and :class:`PlanMetrics`): SR, mAcc, mSIoU, ... of integer plans, as
  ``clad-eval`` computes them (``clad.evaluation.metrics``).

Inside clad: ``windows`` (``WindowStore``, the one reader, and ``Batch``), ``batches`` (the batch
planner), ``splits`` (validation carved from train). The names above load lazily, so importing a
submodule (``clad.data.splits``) costs no torch import.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from schemas import SPLITS

if TYPE_CHECKING:
    from clad.data.dataset import WindowDataset, WindowItem
    from clad.data.windows import Norm, WindowsMeta, WindowStore
    from clad.evaluation.metrics import PlanMetrics, plan_metrics

_LAZY = {
    "WindowDataset": "clad.data.dataset",
    "WindowItem": "clad.data.dataset",
    "WindowStore": "clad.data.windows",
    "WindowsMeta": "clad.data.windows",
    "Norm": "clad.data.windows",
    "PlanMetrics": "clad.evaluation.metrics",
    "plan_metrics": "clad.evaluation.metrics",
}

__all__ = [
    "SPLITS",
    "Norm",
    "PlanMetrics",
    "WindowDataset",
    "WindowItem",
    "WindowStore",
    "WindowsMeta",
    "plan_metrics",
]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'clad.data' has no attribute {name!r}")
    return getattr(importlib.import_module(_LAZY[name]), name)
