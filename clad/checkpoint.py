"""Checkpoints: everything needed to rebuild a trained model, and to resume its training.

A checkpoint holds the run config, the data sizes, the store facts the model depends on (schema
version, digest, normalisation statistics, action descriptions, task names), the weights of the
diffusion model (raw and EMA), of the classifier, and, when training is not finished, the
optimiser and RNG state. It is loaded with ``torch.load(weights_only=True)``: plain containers
and tensors only, nothing is unpickled.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from clad import __version__
from clad.classifier import TaskClassifier
from clad.config import ConfigError, DataDims, RunConfig, from_dict, to_dict
from clad.model import CLAD
from clad.vae import VAE, Normalization
from schemas import StoreError, layout

FORMAT = "clad-checkpoint"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class RunMeta:
    """Facts about the store a model was trained on."""

    dataset: str
    setting: str
    horizon: int
    schema_version: str
    store_digest: str
    text_encoder: str
    action_descriptions: tuple[str, ...]
    task_names: tuple[str, ...]
    norm: dict[str, list[float]] = field(repr=False)  # obs_min, obs_max, text_min, text_max
    # M frames per observation (O = M * D); checkpoints older than this field had layout's M
    m_frames: int = layout.M_FRAMES

    @classmethod
    def from_store(cls, ws: Any) -> RunMeta:
        """From an open ``clad.data.WindowStore``."""
        m = ws.meta
        norm = {k: [float(v) for v in getattr(ws.norm, k)] for k in _NORM_KEYS}
        return cls(
            dataset=m.dataset,
            setting=m.setting,
            horizon=int(m.horizon),
            schema_version=str(m.schema_version),
            store_digest=str(m.digest),
            text_encoder=str(m.text_encoder),
            action_descriptions=tuple(ws.action_descriptions()),
            task_names=tuple(ws.task_names()),
            norm=norm,
            m_frames=int(m.m_frames),
        )

    def normalization(self) -> Normalization:
        tensors = {k: torch.tensor(self.norm[k], dtype=torch.float32) for k in _NORM_KEYS}
        return Normalization(**tensors)


_NORM_KEYS = ("obs_min", "obs_max", "text_min", "text_max")


@dataclass
class LoadedRun:
    config: RunConfig
    dims: DataDims
    meta: RunMeta
    model: CLAD  # EMA weights when the checkpoint has them (what evaluation uses)
    classifier: TaskClassifier
    progress: dict[str, int]  # steps done per stage: vae, classifier, diffusion
    weights: str  # "ema" or "raw"
    training: dict[str, Any]  # optimiser / RNG state for resuming ({} when absent)
    raw_state: dict[str, torch.Tensor]  # the diffusion weights before averaging
    ema_state: dict[str, torch.Tensor] | None  # their EMA (None before the EMA exists)

    @property
    def vae(self) -> VAE | None:
        return self.model.vae


def build_modules(config: RunConfig, dims: DataDims) -> tuple[CLAD, TaskClassifier]:
    """Fresh (untrained) diffusion model and classifier for a config and data sizes."""
    model = CLAD(config.model, dims)
    classifier = TaskClassifier(config.model.classifier, dims.obs_dim, dims.n_tasks)
    return model, classifier


def save_checkpoint(
    path: str | Path,
    *,
    config: RunConfig,
    dims: DataDims,
    meta: RunMeta,
    model: CLAD,
    classifier: TaskClassifier,
    progress: dict[str, int],
    ema: CLAD | None = None,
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
        "model": model.state_dict(),
        "ema": ema.state_dict() if ema is not None else None,
        "classifier": classifier.state_dict(),
        "training": training or {},
    }
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu", weights: str = "ema"
) -> LoadedRun:
    """Rebuild the run from a checkpoint alone; ``weights="raw"`` skips the EMA weights.

    Anything missing or of the wrong shape is a ``StoreError`` naming the file and the key.
    """
    path = Path(path)
    payload = _read_payload(path, map_location)
    config, dims, meta = _run_facts(path, payload)
    model, classifier = build_modules(config, dims)
    for key in ("model", "ema"):
        if key == "model" or payload[key] is not None:
            check_state(path, key, payload[key], model)
    check_state(path, "classifier", payload["classifier"], classifier)
    use_ema = weights == "ema" and payload["ema"] is not None
    model.load_state_dict(payload["ema"] if use_ema else payload["model"])
    classifier.load_state_dict(payload["classifier"])
    model.to(map_location).eval()
    classifier.to(map_location).eval()
    return LoadedRun(
        config=config,
        dims=dims,
        meta=meta,
        model=model,
        classifier=classifier,
        progress=payload["progress"],
        weights="ema" if use_ema else "raw",
        training=payload["training"],
        raw_state=payload["model"],
        ema_state=payload["ema"],
    )


_KEYS = ("format_version", "config", "dims", "meta", "progress", "model", "ema", "classifier")


def _read_payload(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    if not path.is_file():
        raise StoreError(path, "no such checkpoint")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one user error
        raise StoreError(path, f"not a readable checkpoint ({type(exc).__name__})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise StoreError(path, "not a clad checkpoint", field="format")
    for key in _KEYS:
        if key not in payload:
            raise StoreError(path, "missing from the checkpoint", key)
    if payload["format_version"] != FORMAT_VERSION:
        raise StoreError(path, f"format version {payload['format_version']}", "format_version")
    progress = payload["progress"]
    if not isinstance(progress, dict) or not all(isinstance(v, int) for v in progress.values()):
        raise StoreError(path, f"expected steps per stage, got {progress!r}", "progress")
    payload.setdefault("training", {})
    return payload


def _run_facts(path: Path, payload: dict[str, Any]) -> tuple[RunConfig, DataDims, RunMeta]:
    """The config, data sizes and store facts of a checkpoint, each checked."""
    try:
        config = from_dict(RunConfig, _table(path, payload, "config"))
    except ConfigError as exc:
        raise StoreError(path, str(exc), "config") from exc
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
    return config, dims, meta


def _build(path: Path, key: str, cls: type, fields: dict[str, Any]) -> Any:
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
