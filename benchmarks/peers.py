"""The peers' training steps, from their own code in a reference checkout outside this tree.

``PeerStep.open(folder, method, preset, store)`` finds the peer of one of our planners in
``folder`` (``PDPP``: MCG-NJU/PDPP; ``Action_diffusion``: TWWinde/Action_diffusion; ``KEPP``,
``SCHEMA``), imports its modules from there (nothing of theirs is copied here), builds their
model at our preset's sizes as their ``main_distributed*.py`` does, and runs their own
``Trainer.train`` on our batches (in their tuple layout: observations, actions, task). Their
loops call ``.cuda()`` on every batch and model; on a CPU those calls are made to return the
tensor or module itself while their loop runs (``_cuda_as_cpu``), nothing else of theirs is
changed. A peer that is absent, needs a package this environment lacks, or is not wired yet
says so in ``note`` and is not timed.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

FOLDERS = {
    "pdpp": "PDPP",
    "actiondiffusion": "Action_diffusion/action_diffusion",
    "kepp": "KEPP",
    "schema": "SCHEMA",
}
NOT_WIRED = {
    "kepp": "KEPP: its plan model's batches carry LLM and graph path labels (batch[2], batch[3]) "
    "that this harness does not build yet",
    "schema": "SCHEMA: its training loop (main.py) is not wired into this harness yet",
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


@contextlib.contextmanager
def _cuda_as_cpu() -> Iterator[None]:
    """``Tensor.cuda`` and ``Module.cuda`` return their object while their loop runs."""
    saved = torch.Tensor.cuda, torch.nn.Module.cuda
    torch.Tensor.cuda = lambda self, *args, **kwargs: self  # type: ignore[method-assign]
    torch.nn.Module.cuda = lambda self, *args, **kwargs: self  # type: ignore[method-assign]
    try:
        yield
    finally:
        torch.Tensor.cuda, torch.nn.Module.cuda = saved  # type: ignore[method-assign]


class PeerStep:
    """One peer's training step, or the reason it is not timed (``ready`` False)."""

    def __init__(self, note: str, trainer: _TheirTrainer | None = None):
        self.note, self._trainer, self.ready = note, trainer, trainer is not None

    @classmethod
    def open(cls, folder: str, method: str, preset: str, store: str) -> PeerStep:
        if method not in FOLDERS:
            return cls("no peer (ours)")
        root = Path(folder) / FOLDERS[method]
        name = FOLDERS[method].split("/")[0]
        if not root.is_dir():
            return cls(f"{name}: no checkout in {folder}")
        if method in NOT_WIRED:
            return cls(NOT_WIRED[method])
        try:
            with _their_code(root):
                trainer = _TheirTrainer(method, _our_config(method, preset, store))
        except ImportError as exc:
            return cls(f"{name}: needs {exc.name} (pip install einops tensorboardX)")
        return cls(f"{name}'s Trainer.train on the CPU (its .cuda() calls made no-ops)", trainer)

    def time(self, batches: list[Any]) -> float:
        """Seconds per step of their loop over ``batches[1:]`` (the first one warms up)."""
        assert self._trainer is not None  # ready
        self._trainer.run(batches[:1])
        t0 = time.perf_counter()
        self._trainer.run(batches[1:])
        return (time.perf_counter() - t0) / (len(batches) - 1)


def _our_config(method: str, preset: str, store: str) -> Any:
    from clad.config import build_config

    base = {"data": {"store": store, "dataset": "toy", "horizon": 3}, "out_dir": "x"}
    return build_config(preset, method=method, base=base)


class _TheirTrainer:
    """Their ``Trainer`` around their model at our sizes (CrossTask: A 105, O 3 x 512, C 2)."""

    def __init__(self, method: str, config: Any):
        T, C, A, obs = 3, 2, 105, 3 * 512
        helpers = importlib.import_module("model.helpers")
        stage, ema = config.train.diffusion, config.train
        if method == "pdpp":
            diffusion = importlib.import_module("model.diffusion")
            temporal = importlib.import_module("model.temporal")
            unet = config.model.unet
            net = temporal.TemporalUnet(A + obs + C, dim=unet.dim, dim_mults=tuple(unet.dim_mults))
            extra: dict[str, Any] = {}
            trainer_module = importlib.import_module("utils.training")
        else:  # actiondiffusion: its attention U-Net and its text-embedding noise
            diffusion = importlib.import_module("model.diffusion_act")
            temporal = importlib.import_module("model.temporal_act")
            unet = config.model.attention_unet
            net = temporal.TemporalUnet(
                A + obs + C, A, dim=unet.dim, dim_mults=tuple(unet.dim_mults)
            )
            extra = {"act_emd": torch.randn(A, 512)}  # the action texts' embeddings [A, 512]
            trainer_module = importlib.import_module("utils.training_act")
        model = diffusion.GaussianDiffusion(
            net, T, obs, A, C, config.model.diffusion.n_steps,
            loss_type="Weighted_MSE", clip_denoised=True,
        )  # fmt: skip
        self.trainer = trainer_module.Trainer(
            model, [], ema.ema_decay, stage.lr, 1, ema.ema_start, ema.ema_every, 100, **extra
        )
        # their main: both models DataParallel (so ``.module``), here on no GPU
        self.trainer.model = torch.nn.DataParallel(self.trainer.model)
        self.trainer.ema_model = torch.nn.DataParallel(self.trainer.ema_model)
        self.args = argparse.Namespace(
            class_dim=C, action_dim=A, observation_dim=obs, mask_type="multi_add",
            dataset="crosstask", seed=0,
        )  # fmt: skip
        schedule = helpers.get_lr_schedule_with_warmup  # ActionDiffusion's takes its args first
        first = (self.args,) if method == "actiondiffusion" else ()
        self.scheduler = schedule(*first, self.trainer.optimizer, stage.steps)
        self._module = trainer_module

    def run(self, batches: list[Any]) -> None:
        """Their ``Trainer.train`` over ``batches``, one step each."""
        theirs = [(b.obs, b.actions, b.task) for b in batches]  # [B, 2, O], [B, T], [B]
        self.trainer.dataloader = self._module.cycle(theirs)
        with _cuda_as_cpu():
            self.trainer.train(len(theirs), False, self.args, self.scheduler)
