"""The peers' training steps, from their own code in a reference checkout outside this tree.

``PeerStep.open(folder, method, preset, store)`` finds the peer of one of our planners in
``folder`` (``PDPP``: MCG-NJU/PDPP; ``Action_diffusion``, ``KEPP``, ``SCHEMA``), imports its
modules from there (nothing of theirs is copied here) and builds them at our preset's sizes.
Their ``Trainer.train`` moves every batch with ``.cuda()``, so on a CPU this harness drives
their own modules as that method does: the batch packed on the host as they pack it, their
diffusion model's ``loss``, ``backward``, their AdamW (weight decay 0) and LR schedule, their
EMA every 10 steps, ``loss.item()`` every step. A peer that is absent, needs a package this
environment lacks, or is not wired yet says so in ``note`` and is not timed.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

FOLDERS = {
    "pdpp": "PDPP",
    "actiondiffusion": "Action_diffusion",
    "kepp": "KEPP",
    "schema": "SCHEMA",
}
# their checkouts' top-level packages, which clash from one peer to the next
_THEIR_PACKAGES = ("model", "utils", "dataloader")


@contextlib.contextmanager
def _their_code(root: Path) -> Iterator[None]:
    """``root`` first on ``sys.path``, and their packages forgotten before and after."""

    def forget() -> None:
        for name in [m for m in sys.modules if m.split(".")[0] in _THEIR_PACKAGES]:
            del sys.modules[name]

    forget()
    sys.path.insert(0, str(root))
    try:
        yield
    finally:
        sys.path.remove(str(root))
        forget()


class PeerStep:
    """One peer's training step, or the reason it is not timed (``ready`` False)."""

    def __init__(self, note: str, step: Any = None):
        self.note, self._step, self.ready = note, step, step is not None

    @classmethod
    def open(cls, folder: str, method: str, preset: str, store: str) -> PeerStep:
        if method not in FOLDERS:
            return cls("no peer (ours)")
        root = Path(folder) / FOLDERS[method]
        if not root.is_dir():
            return cls(f"{FOLDERS[method]}: no checkout in {folder}")
        if method != "pdpp":
            return cls(f"{FOLDERS[method]}: present, not wired into this harness yet")
        try:
            with _their_code(root):
                step = _PdppStep(_our_config(method, preset, store))
        except ImportError as exc:
            return cls(f"PDPP: needs {exc.name} (pip install einops tensorboardX)")
        return cls("PDPP's modules on the CPU (their Trainer.train needs CUDA)", step)

    def time(self, batches: list[Any]) -> float:
        """Seconds per step over ``batches[1:]`` (the first one warms up)."""
        self._step(batches[0])
        t0 = time.perf_counter()
        for batch in batches[1:]:
            self._step(batch)
        return (time.perf_counter() - t0) / (len(batches) - 1)


def _our_config(method: str, preset: str, store: str) -> Any:
    from clad.config import build_config

    base = {"data": {"store": store, "dataset": "toy", "horizon": 3}, "out_dir": "x"}
    return build_config(preset, method=method, base=base)


class _PdppStep:
    """PDPP's diffusion step (utils/training.py ``Trainer.train``) on their modules."""

    def __init__(self, config: Any):
        diffusion = importlib.import_module("model.diffusion")
        temporal = importlib.import_module("model.temporal")
        helpers = importlib.import_module("model.helpers")
        training = importlib.import_module("utils.training")
        meta = config.model
        self.T, self.C, self.A = 3, 2, 105
        self.O = 3 * 512
        net = temporal.TemporalUnet(
            self.A + self.O + self.C, dim=meta.unet.dim, dim_mults=tuple(meta.unet.dim_mults)
        )
        self.model = diffusion.GaussianDiffusion(
            net, self.T, self.O, self.A, self.C, meta.diffusion.n_steps,
            loss_type="Weighted_MSE", clip_denoised=True,
        )  # fmt: skip
        self.ema, self.ema_model = training.EMA(0.995), copy.deepcopy(self.model)
        stage = config.train.diffusion
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=stage.lr, weight_decay=0.0)
        self.scheduler = helpers.get_lr_schedule_with_warmup(self.optimizer, stage.steps)
        self.step_count = 0
        self.model.train()

    def _inputs(self, batch: Any) -> tuple[torch.Tensor, dict[Any, torch.Tensor]]:
        """The packed [B, T, C + A + O] tensor and its conditions, as their loop builds them."""
        obs, actions, task = batch.obs, batch.actions, batch.task
        bs, T, C, A = obs.shape[0], self.T, self.C, self.A
        x = torch.zeros((bs, T, C + A + self.O))
        x[:, 0, C + A :] = obs[:, 0, :]
        x[:, -1, C + A :] = obs[:, -1, :]
        labels = actions.reshape(-1)
        onehot = torch.zeros((labels.size(0), A))
        onehot[torch.arange(len(labels)), labels] = 1.0
        x[:, :, C : C + A] = onehot.reshape(bs, T, -1)
        task_onehot = torch.zeros((bs, C))
        task_onehot[torch.arange(bs), task] = 1.0
        task_rows = task_onehot.unsqueeze(1).repeat(1, T, 1)
        x[:, :, :C] = task_rows
        return x, {0: obs[:, 0, :].float(), T - 1: obs[:, -1, :].float(), "task": task_rows}

    def __call__(self, batch: Any) -> None:
        x, cond = self._inputs(batch)
        loss = self.model.loss(x, cond)
        loss.backward()
        loss.item()  # their AverageMeter, every step
        self.optimizer.step()
        self.optimizer.zero_grad()
        self.scheduler.step()
        if self.step_count % 10 == 0:  # update_ema_every; step_start_ema 400 is passed here
            self.ema.update_model_average(self.ema_model, self.model)
        self.step_count += 1
