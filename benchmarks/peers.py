"""The peers' training steps, from their own code in a reference checkout outside this tree.

``PeerStep.open(folder, method, planner, device, workdir)`` finds the peer of one of our
planners in ``folder`` (``PDPP``: MCG-NJU/PDPP; ``Action_diffusion``: TWWinde/Action_diffusion;
``KEPP``: its ``plan/``; ``SCHEMA``), imports its modules from there (nothing of theirs is copied
here), builds their model at the sizes of our opened ``planner`` (its config, which
:func:`same_network` made the peer's network, and its store's dims) as their main does, and runs
their own training loop on our batches, in their tuple layout:

- PDPP, ActionDiffusion: their ``Trainer.train`` on (observations, actions, task);
- KEPP: its plan model's ``Trainer.train`` on (observations, actions, LLM paths, graph paths),
  both paths our planner's retrieved train paths [B, 2, T] (its released lists hold the same
  graph paths in both, ``plan/dataloader/data_load.py:L135-136``);
- SCHEMA: its ``main.train(args)`` over one epoch of our batches (``peer_schema.py``).

On a CPU their ``.cuda()`` calls return the tensor or module itself while their code runs
(``_cuda_as_cpu``); on a GPU they are real. Nothing else of theirs is changed. A peer that is
absent, needs a package this environment lacks, or fails says so in ``note`` and is not timed.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

FOLDERS = {
    "pdpp": "PDPP",
    "actiondiffusion": "Action_diffusion/action_diffusion",
    "kepp": "KEPP/plan",
    "schema": "SCHEMA",
}
# their checkouts' top-level modules, which clash from one peer to the next
_THEIR_MODULES = (
    "model", "models", "utils", "dataloader", "dataset", "metrics", "tools", "clip", "main",
)  # fmt: skip
# the table of the validated stage's optimisation in each planner's config
STAGE_TABLE = {
    "pdpp": "diffusion", "actiondiffusion": "diffusion", "kepp": "diffusion", "schema": "schema",
}  # fmt: skip
# what a recipe sets that is neither the network nor the step: sizes (the preset's stay), the
# schedule's lengths, evaluation and bookkeeping
NOT_THE_NETWORK = frozenset({
    "dim", "dim_mults", "d_model", "heads", "mid_heads", "layers", "hidden", "wide", "latent",
    "constraint_hidden", "batch_size", "n_steps", "sample_steps", "sampler", "ddim_spacing",
    "steps", "epochs", "warmup_steps", "decay_every", "decay_epochs", "eval_every",
    "eval_every_epochs", "checkpoint_every", "val_windows", "log_every", "ema_start", "seed",
})  # fmt: skip


# -- the same network on our side -----------------------------------------------------------
def same_network(method: str, preset: str, base: Mapping[str, Any]) -> list[str]:
    """``--set`` overrides that make ``method``'s validated stage at ``preset`` its peer's
    network and step: every field of the model, of the loop and of the stage's table that its
    CrossTask recipe (over the paper's defaults: what its code does) sets otherwise, but the
    sizes and lengths. A width its GroupNorms' groups (32 in the peers' code) do not divide is
    raised to their next multiple (``tiny``'s 16 to 32). No peer: none."""
    from clad.config import build_config
    from clad.config.build import flatten
    from clad.config.fields import to_dict

    if method not in STAGE_TABLE:
        return []
    recipe = f"{method}-crosstask"
    theirs = dict(flatten(to_dict(build_config("paper", method=method, base=base, recipe=recipe))))
    ours = dict(flatten(to_dict(build_config(preset, method=method, base=base))))

    def is_step(key: str) -> bool:
        parts = key.split(".")
        if parts[-1] in NOT_THE_NETWORK:
            return False
        return (
            parts[0] == "model"
            or parts[:2] == ["train", STAGE_TABLE[method]]
            or (parts[0] == "train" and len(parts) == 2)
        )

    changed: dict[str, Any] = {}
    for key, value in theirs.items():
        if not is_step(key) or value == ours.get(key):
            continue
        dim = key.removesuffix("n_groups") + "dim"
        if key.endswith(".n_groups") and ours[dim] % value:  # the width first: each is checked
            changed[dim] = -(-ours[dim] // value) * value
        changed[key] = value
    return [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in changed.items()]


# -- timing ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Timing:
    wall: float  # seconds a step
    cpu: float  # this process's CPU seconds a step (time.process_time: all its threads)


class Clock:
    """Wall and process CPU time, read once the GPU's queue has drained."""

    def __init__(self, device: str):
        self.cuda = torch.device(device).type == "cuda"

    def now(self) -> tuple[float, float]:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter(), time.process_time()

    @staticmethod
    def per_step(start: tuple[float, float], end: tuple[float, float], steps: int) -> Timing:
        return Timing((end[0] - start[0]) / steps, (end[1] - start[1]) / steps)


# -- their code ------------------------------------------------------------------------------
@contextlib.contextmanager
def _their_code(root: Path) -> Iterator[None]:
    """``root`` first on ``sys.path``, and their modules forgotten before and after."""

    def forget() -> None:
        for name in [m for m in sys.modules if m.split(".")[0] in _THEIR_MODULES]:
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


@contextlib.contextmanager
def on(device: str) -> Iterator[None]:
    """Their ``.cuda()`` calls: real on a GPU, no-ops on a CPU."""
    if torch.device(device).type == "cuda":
        yield
    else:
        with _cuda_as_cpu():
            yield


@contextlib.contextmanager
def argv(*args: object) -> Iterator[None]:
    """``sys.argv`` as their command line with ``args``, for their parsers."""
    saved = sys.argv
    sys.argv = ["main.py", *map(str, args)]
    try:
        yield
    finally:
        sys.argv = saved


class PeerStep:
    """One peer's training loop, or the reason it is not timed (``ready`` False)."""

    def __init__(self, note: str, loop: Any = None):
        self.note, self._loop, self.ready = note, loop, loop is not None

    @classmethod
    def open(cls, folder: str, method: str, planner: Any, device: str, workdir: Path) -> PeerStep:
        if method not in FOLDERS:
            return cls("no peer (ours)")
        root = Path(folder) / FOLDERS[method]
        name = FOLDERS[method].split("/")[0]
        if not root.is_dir():
            return cls(f"{name}: no checkout in {folder}")
        try:
            with _their_code(root), on(device), contextlib.redirect_stdout(io.StringIO()):
                if method == "schema":
                    from peer_schema import TheirSchema

                    loop: Any = TheirSchema(planner, device, workdir)
                else:
                    loop = _TheirTrainer(method, planner, device)
        except ImportError as exc:
            return cls(f"{name}: needs {exc.name} (pip install --target DIR; PYTHONPATH=...:DIR)")
        except Exception as exc:  # their code: anything it raises is the row's note
            return cls(f"{name}: building it raised {type(exc).__name__}: {exc}")
        return cls(f"{name}: {loop.what}", loop)

    def time(self, batches: list[Any], clock: Clock) -> Timing | None:
        """Their loop over ``batches``, a step each: per step over ``batches[1:]`` (the first
        warms up); None, with the reason in ``note``, if their code raised."""
        try:
            return self._loop.time(batches, clock)
        except Exception as exc:  # their code: anything it raises is the row's note
            self.note += f"; its loop raised {type(exc).__name__}: {exc}"
            self.ready = False
            return None

    def params(self) -> tuple[int, int]:
        """(trained: given a gradient by their last step, all) parameters of their model."""
        return self._loop.params()


class _TheirTrainer:
    """Their ``Trainer`` around their model at our planner's sizes (PDPP, ActionDiffusion, KEPP's
    plan model), both models ``DataParallel`` (so ``.module``) as their main wraps them."""

    def __init__(self, method: str, planner: Any, device: str):
        config, d = planner.config, planner.dims
        self.method, self.planner, self.device = method, planner, device
        build = {"pdpp": _pdpp, "actiondiffusion": _actiondiffusion, "kepp": _kepp}[method]
        model, self._module, extra, self.args = build(config, d)
        stage, train = getattr(config.train, STAGE_TABLE[method]), config.train
        self.trainer = self._module.Trainer(
            model, [], train.ema_decay, stage.lr, 1, train.ema_start, train.ema_every, 100, **extra
        )
        self.trainer.model = torch.nn.DataParallel(self.trainer.model)
        self.trainer.ema_model = torch.nn.DataParallel(self.trainer.ema_model)
        if torch.device(device).type == "cuda":  # their main: DataParallel(...).cuda()
            self.trainer.model, self.trainer.ema_model = (
                self.trainer.model.cuda(), self.trainer.ema_model.cuda()
            )  # fmt: skip
        schedule = importlib.import_module("model.helpers").get_lr_schedule_with_warmup
        first = (self.args,) if method == "actiondiffusion" else ()  # its takes its args first
        self.scheduler = schedule(*first, self.trainer.optimizer, stage.steps)
        self.what = f"its Trainer.train ({_cuda_words(device)})"

    def _theirs(self, batch: Any) -> tuple[torch.Tensor, ...]:
        """A batch as their loader yields it, on the CPU: obs [B, 2, O], actions [B, T], then
        task [B], or KEPP's LLM and graph paths [B, 2, T] each."""
        obs, actions = batch.obs.cpu(), batch.actions.cpu()
        if self.method == "kepp":
            paths = self.planner.train_paths(batch.index).cpu()
            return obs, actions, paths, paths
        return obs, actions, batch.task.cpu()

    def _run(self, theirs: list[tuple[torch.Tensor, ...]]) -> None:
        self.trainer.dataloader = self._module.cycle(theirs)
        with on(self.device):
            self.trainer.train(len(theirs), False, self.args, self.scheduler)

    def time(self, batches: list[Any], clock: Clock) -> Timing:
        theirs = [self._theirs(b) for b in batches]
        self._run(theirs[:1])
        start = clock.now()
        self._run(theirs[1:])
        return clock.per_step(start, clock.now(), len(theirs) - 1)

    def params(self) -> tuple[int, int]:
        params, state = list(self.trainer.model.parameters()), self.trainer.optimizer.state
        return sum(p.numel() for p in params if p in state), sum(p.numel() for p in params)


def _cuda_words(device: str) -> str:
    return "on cuda" if torch.device(device).type == "cuda" else "its .cuda() calls no-ops"


def _pdpp(config: Any, d: Any) -> tuple[Any, Any, dict[str, Any], Any]:
    """Their model (``main_distributed.py:L119-128``) at our sizes, its module, its args."""
    C, A, obs = d.n_tasks, d.n_actions, d.obs_dim
    temporal = importlib.import_module("model.temporal")
    unet = config.model.unet
    net = temporal.TemporalUnet(C + A + obs, dim=unet.dim, dim_mults=tuple(unet.dim_mults))
    model = importlib.import_module("model.diffusion").GaussianDiffusion(
        net, d.horizon, obs, A, C, config.model.diffusion.n_steps,
        loss_type="Weighted_MSE", clip_denoised=True,
    )  # fmt: skip
    args = argparse.Namespace(class_dim=C, action_dim=A, observation_dim=obs)
    return model, importlib.import_module("utils.training"), {}, args


def _actiondiffusion(config: Any, d: Any) -> tuple[Any, Any, dict[str, Any], Any]:
    """Its attention U-Net (``main_distributed_act.py:L166-177``) and its text-embedding noise."""
    C, A, obs = d.n_tasks, d.n_actions, d.obs_dim
    temporal = importlib.import_module("model.temporal_act")
    unet = config.model.attention_unet
    net = temporal.TemporalUnet(C + A + obs, A, dim=unet.dim, dim_mults=tuple(unet.dim_mults))
    model = importlib.import_module("model.diffusion_act").GaussianDiffusion(
        net, d.horizon, obs, A, C, config.model.diffusion.n_steps,
        loss_type="Weighted_MSE", clip_denoised=True,
    )  # fmt: skip
    extra = {"act_emd": torch.randn(A, d.text_dim)}  # the action texts' embeddings [A, Dt]
    args = argparse.Namespace(
        class_dim=C, action_dim=A, observation_dim=obs, mask_type="multi_add",
        dataset="crosstask", seed=0,
    )  # fmt: skip
    return model, importlib.import_module("utils.training_act"), extra, args


def _kepp(config: Any, d: Any) -> tuple[Any, Any, dict[str, Any], Any]:
    """Its plan model (``plan/main_distributed.py:L120-128``): x = [PKG A | LLM A | A | O]. Its
    ``utils/one_hot.py`` parses the command line when imported: ours, at our sizes."""
    A, obs = d.n_actions, d.obs_dim
    sizes = ("--horizon", d.horizon, "--action_dim", A, "--observation_dim", obs)
    with argv(*sizes, "--class_dim_graph", A, "--class_dim_llama", A):
        module = importlib.import_module("utils.training")
        args = importlib.import_module("utils.args").get_args()
    temporal = importlib.import_module("model.temporal")
    unet = config.model.unet
    net = temporal.TemporalUnet(3 * A + obs, dim=unet.dim, dim_mults=tuple(unet.dim_mults))
    model = importlib.import_module("model.diffusion").GaussianDiffusion(
        net, d.horizon, obs, A, A, A, config.model.diffusion.n_steps,
        loss_type="Weighted_MSE", clip_denoised=True,
    )  # fmt: skip
    return model, module, {}, args
