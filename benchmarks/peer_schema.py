"""SCHEMA's own training, its ``main.train(args)``, over our batches (``peers.py`` opens it).

Their ``train`` builds its ``ProcedureModel`` from its parser's ``args`` (here at our planner's
sizes: ``--embed_dim`` its d_model, ``--attn_heads``, ``--num_layers``, ...), its AdamW and
StepLR, runs its epoch loop (the four losses, backward, step, its per-step accuracies), then
validates and saves. It runs unchanged for one epoch of our batches, in a scratch directory: it
writes ``logs/`` there and reads ``data/state_description_features/coin_state_prompt_features.npy``,
where our store's state descriptions [A, 6, Dd] are written (its COIN branch: its CrossTask one
parses CrossTask's annotation files first; the model is the same). The names that its
``__main__`` block and its imports bind in ``main`` are bound to the harness's while it runs:
``ProcedureDataset`` (our train batches in order, no valid ones), ``DataLoader`` (the batches
themselves, in this process: its 4 worker processes would time their start-up) and
``ProcedureModel`` (theirs, kept to count its parameters). Its ``clip`` package (description
extraction, never called by ``train``) is left out where it cannot be imported. The clock is read
as their loop asks for each batch, and once after the last.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
import os
import sys
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from peers import Clock, Timing, argv, on


class TheirSchema:
    """Their ``main`` at our planner's sizes, with our store's descriptions in its data folder."""

    def __init__(self, planner: Any, device: str, workdir: Path):
        self.main, left_out = _import_main()
        self.device, self.workdir, self.rounds = device, workdir, 0
        self.frames = planner.dims.m_frames
        self.transitions = planner.transitions.cpu().numpy()
        features = workdir / "data" / "state_description_features"
        features.mkdir(parents=True, exist_ok=True)
        np.save(features / "coin_state_prompt_features.npy", planner.net.descriptions.cpu().numpy())
        self.argv = _their_args(planner)
        self.model: torch.nn.Module | None = None
        where = "on cuda" if torch.cuda.is_available() else "on the CPU"
        if torch.cuda.is_available() != (torch.device(device).type == "cuda"):
            where += f" (its train() takes cuda whenever one is visible; ours is on {device})"
        self.what = f"its main.train(args), one epoch {where}{left_out}"

    def _theirs(self, batch: Any) -> tuple[torch.Tensor, ...]:
        """A batch as its PDPP-split loader yields it: states [B, T+1, D] (the start's and the
        goal's frame means first and last; the middle ones, which its encoder computes but
        nothing reads, zeros), actions [B, T], task [B]."""
        ends = batch.obs.cpu().unflatten(2, (self.frames, -1)).mean(2)  # [B, 2, D]
        states = ends.new_zeros(ends.shape[0], batch.actions.shape[1] + 1, ends.shape[2])
        states[:, 0], states[:, -1] = ends[:, 0], ends[:, 1]
        return states, batch.actions.cpu(), batch.task.cpu()

    def time(self, batches: list[Any], clock: Clock) -> Timing:
        stamped = _Stamped([self._theirs(b) for b in batches], clock)
        self.rounds += 1
        with argv(*self.argv, "--model_name", f"bench{self.rounds}"):
            args = self.main.create_parser()
        bound = {
            "ProcedureDataset": _windows(stamped, self.transitions),
            "DataLoader": lambda dataset, **_: dataset.batches,
            "ProcedureModel": self._kept(self.main.ProcedureModel),  # imported by main
        }
        with (
            _bound(self.main, bound),
            contextlib.chdir(self.workdir),
            _kept_state(),
            on(self.device),
        ):
            self.main.train(args)
        return clock.per_step(stamped.stamps[1], stamped.stamps[-1], len(batches) - 1)

    def _kept(self, their_class: Any) -> Any:
        def build(*args: Any, **kwargs: Any) -> Any:
            self.model = their_class(*args, **kwargs)
            return self.model

        return build

    def params(self) -> tuple[int, int]:
        assert self.model is not None  # timed
        params = list(self.model.parameters())
        trained = sum(p.numel() for p in params if p.grad is not None)
        return trained, sum(p.numel() for p in params)


def _import_main() -> tuple[Any, str]:
    """Their ``main`` module, and what of it was left out (its ``clip`` package needs
    torchvision, pkg_resources and ftfy; PyPI's torchvision does not import beside a CPU torch)."""
    left_out = ""
    try:
        importlib.import_module("clip")
    except ImportError as exc:
        for name in [m for m in sys.modules if m.split(".")[0] == "clip"]:
            del sys.modules[name]
        sys.modules["clip"] = types.ModuleType("clip")
        left_out = f"; its clip package left out (it needs {exc.name}; train() never calls it)"
    return importlib.import_module("main"), left_out


def _their_args(planner: Any) -> list[object]:
    """Their command line at our sizes (``scripts/run_crosstask.sh``'s flags)."""
    cfg, d, train = planner.config.model.schema, planner.dims, planner.config.train
    stage = train.schema
    line: list[object] = [
        "--num_layers", cfg.layers, "--attn_heads", cfg.heads, "--mlp_ratio", cfg.mlp_ratio,
        "--dropout", cfg.dropout, "--embed_dim", cfg.d_model, "--max_traj_len", d.horizon,
        "--img_input_dim", d.obs_dim // d.m_frames, "--text_input_dim", d.states_dim,
        "--num_action", d.n_actions, "--num_tasks", d.n_tasks, "--dataset", "coin",
        "--epochs", 1, "--batch_size", train.batch_size, "--lr", stage.lr,
        "--step_size", stage.decay_epochs, "--lr_decay", stage.decay_gamma, "--seed", train.seed,
    ]  # fmt: skip
    return [*line, "--no_state_task"] if not cfg.state_task else line


class _Stamped:
    """Their loop's batches, the clock read as each is asked for and once after the last."""

    def __init__(self, batches: list[tuple[torch.Tensor, ...]], clock: Clock):
        self.batches, self.clock = batches, clock
        self.stamps: list[tuple[float, float]] = []

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self) -> Iterator[tuple[torch.Tensor, ...]]:
        for batch in self.batches:
            self.stamps.append(self.clock.now())
            yield batch
        self.stamps.append(self.clock.now())


def _windows(train: _Stamped, transitions: np.ndarray) -> type:
    class Windows:
        """Our windows in place of its ``ProcedureDataset``: the train batches, no valid ones."""

        def __init__(self, *args: Any, mode: str, **kwargs: Any):
            self.batches = train if mode == "train" else []
            self.transition_matrix = transitions  # [A, A] row-normalised, as its loaders'

        def __len__(self) -> int:
            return len(self.batches)

    return Windows


@contextlib.contextmanager
def _bound(module: Any, names: dict[str, Any]) -> Iterator[None]:
    """``module``'s ``names`` bound to these values, and as they were after (or unbound)."""
    saved = {name: module.__dict__[name] for name in names if name in module.__dict__}
    module.__dict__.update(names)
    try:
        yield
    finally:
        for name in names:
            module.__dict__.pop(name)
        module.__dict__.update(saved)


@contextlib.contextmanager
def _kept_state() -> Iterator[None]:
    """What its ``train`` changes for the whole process, as it was after: the RNGs and cuDNN's
    flags (``setup_seed``), ``PYTHONHASHSEED``, the root logger's handlers (``get_logger``,
    their console output kept off ours)."""
    cudnn = torch.backends.cudnn
    flags, seed = (cudnn.benchmark, cudnn.deterministic), os.environ.get("PYTHONHASHSEED")
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        with torch.random.fork_rng(), contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        cudnn.benchmark, cudnn.deterministic = flags
        if seed is None:
            os.environ.pop("PYTHONHASHSEED", None)
        else:
            os.environ["PYTHONHASHSEED"] = seed
        for handler in [h for h in root.handlers if h not in handlers]:
            root.removeHandler(handler)
            handler.close()
        root.setLevel(level)
