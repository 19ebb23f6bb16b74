"""Run directories and checkpoints: everything needed to rebuild a trained planner and resume it.

A checkpoint holds the run config, the data sizes, the store facts the planner depends on, its
state dict and EMA, and, while training is unfinished, the optimiser and RNG states. It is loaded
with ``torch.load(weights_only=True)``; one of another format is refused in one line.
Details: docs/training.md#the-run-directory.
"""

from __future__ import annotations

import errno
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import torch

from clad import __version__
from clad.config import ConfigError, DataDims, RunConfig, config_from_dict, to_dict
from clad.data.meta import RunMeta
from clad.planners import planner_class
from schemas import StoreError

if TYPE_CHECKING:
    from clad.planners.base import Planner

FORMAT = "clad-checkpoint"
FORMAT_VERSION = (
    4  # 3: the config holds only the planner's own options; 4: KEPP keeps its tie order
)
LAST, BEST = "last.pt", "best.pt"


@dataclass(frozen=True)
class RunDir:
    """The files of a run directory: clad-train writes them, clad-eval and clad-plan read them."""

    path: Path

    @property
    def config(self) -> Path:
        return self.path / "config.json"  # the run's config, as --config reads it

    @property
    def metrics(self) -> Path:
        return self.path / "metrics.jsonl"  # one record per logged step and validation

    @property
    def metrics_csv(self) -> Path:
        return self.path / "metrics.csv"  # the same rows, with --logger csv

    @property
    def summary(self) -> Path:
        return self.path / "run.json"  # written when training ends: the selected checkpoint

    @property
    def tensorboard(self) -> Path:
        return self.path / "tensorboard"  # with --logger tensorboard

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def last(self) -> Path:
        return self.checkpoints / LAST  # every checkpoint_every steps and at each stage's end

    @property
    def best(self) -> Path:
        return self.checkpoints / BEST  # the best validation SR

    def find_checkpoint(self, which: str) -> Path:
        """``best.pt`` (or ``last.pt`` when there is no best, or when ``which`` is "last")."""
        names = [BEST, LAST] if which == "best" else [LAST]
        for name in names:
            if (self.checkpoints / name).is_file():
                return self.checkpoints / name
        raise StoreError(
            self.checkpoints,
            f"no {' or '.join(names)}: is {self.path} a finished clad-train run?",
        )


_T = TypeVar("_T")


@dataclass
class LoadedRun:
    config: RunConfig
    dims: DataDims
    meta: RunMeta
    planner: Planner  # EMA weights when the checkpoint has them (what evaluation uses)
    progress: dict[str, int]  # steps done per stage, e.g. vae, classifier, diffusion
    weights: str  # "ema" or "raw"
    training: dict[str, Any]  # optimiser / RNG state for resuming ({} when absent)
    raw_state: dict[str, torch.Tensor]  # the planner's weights before averaging
    ema_state: dict[str, torch.Tensor] | None  # their EMA (None before the EMA exists)


def resolve_device(device: str) -> str:
    """``auto``: CUDA when there is a GPU; ``cuda`` without one is a one-line ``ConfigError``."""
    from clad.training.ddp import resolve_device as resolve

    resolved = resolve(device, option="--device")
    return "cuda" if resolved.type == "cuda" else str(resolved)


def build_planner(config: RunConfig, dims: DataDims) -> Planner:
    """A fresh (untrained) planner of ``config.method`` for a config and data sizes."""
    return planner_class(config.method)(config, dims)


def save_checkpoint(
    path: str | Path,
    *,
    config: RunConfig,
    dims: DataDims,
    meta: RunMeta,
    planner: Planner,
    progress: dict[str, int],
    ema: Planner | None = None,
    training: dict[str, Any] | None = None,
) -> Path:
    """Write atomically (a temporary file renamed into place), so a crash leaves the old one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "versions": {"clad": __version__, "torch": str(torch.__version__)},
        "config": json.loads(json.dumps(to_dict(config))),
        "dims": asdict(dims),
        "meta": {
            **asdict(meta),
            "action_descriptions": list(meta.action_descriptions),
            "task_names": list(meta.task_names),
        },
        "progress": dict(progress),
        "planner": planner.state_dict(),
        "ema": ema.state_dict() if ema is not None else None,
        "training": training or {},
    }
    _write_atomic(path, payload)
    return path


def _write_atomic(path: Path, payload: dict[str, Any]) -> None:
    """``payload`` at ``path`` whole or not at all: a failed write (a full disk) removes its
    temporary file and keeps the checkpoint that was there, in one line."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        # a file object, not a path: torch then raises the OSError (ENOSPC) itself, where with
        # a path its zip writer reports an opaque "unexpected pos" RuntimeError
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())  # a full disk may only say so when the data reaches it
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        kept = f"the previous {path.name} is kept" if path.is_file() else "nothing was saved"
        if exc.errno == errno.ENOSPC:
            problem = f"no space left on device while saving; {kept}: free space, then re-run"
            raise StoreError(
                path, f"{problem} (training resumes from the last checkpoint)"
            ) from exc
        raise StoreError(path, f"not saved ({exc.strerror or exc}); {kept}") from exc


def load_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu", weights: str = "ema"
) -> LoadedRun:
    """Rebuild the run from a checkpoint alone; ``weights="raw"`` skips the EMA weights.

    Anything missing or of the wrong shape is a ``StoreError`` naming the file and the key.
    """
    path = Path(path)
    payload = _read_payload(path, map_location)
    config, dims, meta = _run_facts(path, payload)
    try:
        planner = build_planner(config, dims)
    except ConfigError as exc:  # a method this clad does not know
        raise StoreError(path, str(exc), "config.method") from exc
    for key in ("planner", "ema"):
        if key == "planner" or payload[key] is not None:
            check_state(path, key, payload[key], planner)
    use_ema = weights == "ema" and payload["ema"] is not None
    planner.load_state_dict(payload["ema"] if use_ema else payload["planner"])
    planner.to(map_location).eval()
    return LoadedRun(
        config=config,
        dims=dims,
        meta=meta,
        planner=planner,
        progress=payload["progress"],
        weights="ema" if use_ema else "raw",
        training=payload["training"],
        raw_state=payload["planner"],
        ema_state=payload["ema"],
    )


_KEYS = ("format_version", "config", "dims", "meta", "progress", "planner", "ema")


def _read_payload(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    if not path.is_file():
        raise StoreError(path, "no such checkpoint")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one user error
        raise StoreError(path, f"not a readable checkpoint ({type(exc).__name__})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise StoreError(path, "not a clad checkpoint", field="format")
    version = payload.get("format_version")
    for key in _KEYS:
        if key not in payload:
            raise StoreError(path, "missing from the checkpoint", key)
    if version != FORMAT_VERSION:
        raise StoreError(
            path, f"format version {version}; this clad reads {FORMAT_VERSION}: train the run "
            "again", "format_version",
        )  # fmt: skip
    progress = payload["progress"]
    if not isinstance(progress, dict) or not all(isinstance(v, int) for v in progress.values()):
        raise StoreError(path, f"expected steps per stage, got {progress!r}", "progress")
    payload.setdefault("training", {})
    return payload


def _run_facts(path: Path, payload: dict[str, Any]) -> tuple[RunConfig, DataDims, RunMeta]:
    """The config, data sizes and store facts of a checkpoint, each checked."""
    try:
        config = config_from_dict(_table(path, payload, "config"))
    except ConfigError as exc:  # name the field when it is the method (the planner to build)
        field = "config.method" if str(exc).startswith("method:") else "config"
        raise StoreError(path, str(exc), field) from exc
    raw_dims, raw_meta = _table(path, payload, "dims"), _table(path, payload, "meta")
    dims = _build(path, "dims", DataDims, raw_dims)
    for name in ("action_descriptions", "task_names"):
        if not isinstance(raw_meta.get(name), list):
            raise StoreError(path, "expected a list", f"meta.{name}")
    meta = _build(
        path,
        "meta",
        RunMeta,
        {
            **raw_meta,
            "action_descriptions": tuple(raw_meta["action_descriptions"]),
            "task_names": tuple(raw_meta["task_names"]),
        },
    )
    for name, value in asdict(dims).items():
        if not isinstance(value, int) or value < 0:
            raise StoreError(path, f"expected a size, got {value!r}", f"dims.{name}")
    text = meta.action_text
    if text is not None and (not isinstance(text, torch.Tensor) or text.dim() != 2):
        raise StoreError(path, "expected an [A, Dt] tensor", "meta.action_text")
    return config, dims, meta


def _build(path: Path, key: str, cls: type[_T], fields: dict[str, Any]) -> _T:
    try:
        return cls(**fields)
    except TypeError as exc:  # a missing or an unknown field
        raise StoreError(path, f"fields do not match ({exc})", key) from exc


def _table(path: Path, payload: dict[str, Any], key: str) -> dict[str, Any]:
    value = payload[key]
    if not isinstance(value, dict):
        raise StoreError(path, f"expected a table, got {type(value).__name__}", key)
    return value


def check_state(path: Path, key: str, state: Any, module: torch.nn.Module) -> None:
    """``state`` has exactly ``module``'s tensors, at its shapes (else a StoreError naming one)."""
    if not isinstance(state, dict):
        raise StoreError(path, f"expected a state dict, got {type(state).__name__}", key)
    expected = module.state_dict()
    missing = [name for name in expected if name not in state]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise StoreError(path, f"missing tensor{more}", f"{key}.{missing[0]}")
    for name, want in expected.items():
        got = state[name]
        if not isinstance(got, torch.Tensor) or got.shape != want.shape:
            shape = list(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise StoreError(
                path, f"shape {shape}, the run's config builds {list(want.shape)}", f"{key}.{name}"
            )
    extra = sorted(set(state) - set(expected))
    if extra:
        more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
        raise StoreError(
            path, f"a tensor the run's config does not build{more}", f"{key}.{extra[0]}"
        )
