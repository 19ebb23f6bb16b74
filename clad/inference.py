"""Planning for new inputs: ``TrainedPlanner.from_checkpoint(path).plan(start, goal, start_text, ...)``.

Observations are feature vectors as the store holds them, or images or video clips through a
visual encoder of ``pipeline.encoders.visual``; descriptions are encoded the way the store
encoded its action texts. ``pipeline`` is imported only inside the functions that need it.
Details: docs/training.md#clad-plan-planning-for-new-inputs.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from schemas import InputError, StoreError, layout, stages
from schemas.arrays import Expect, load_checked
from schemas.reader import StoreReader

if TYPE_CHECKING:
    from clad.training.checkpoint import LoadedRun

FEATURE_SUFFIXES = (".npy", ".npz")
ObsInput = np.ndarray | str | os.PathLike[str] | Sequence[str | os.PathLike[str]]


@dataclass(frozen=True)
class PlanResult:
    """A plan of T actions, with the task the planner planned for (when it predicts one)."""

    actions: tuple[int, ...]  # [T] action indices
    descriptions: tuple[str, ...]  # [T] their descriptions
    task: int | None  # ĉ, the predicted task; None for a planner without a task
    task_name: str | None
    sampler: str  # "ddim:10" or "ddpm:200"
    seed: int

    def to_json(self) -> dict[str, Any]:
        return {
            "actions": list(self.actions),
            "descriptions": list(self.descriptions),
            "task": self.task,
            "task_name": self.task_name,
            "sampler": self.sampler,
            "seed": self.seed,
        }


@dataclass(frozen=True)
class StoredText:
    """The store's action text embeddings and the encoder that made them."""

    encoder: str  # minilm, s3d, import, ...
    embeddings: np.ndarray | None  # float32 [A, Dt]; None when the store cannot be read
    where: str = ""  # the array's location, for errors

    @classmethod
    def read(cls, store_url: str, dataset: str, array: str, shape: tuple[int, int]) -> StoredText:
        """From ``<store>/<dataset>/text/<array>``, checked to be the run's ``shape`` [A, Dt],
        every chunk stored and every value finite; the array name alone when the store or the
        array is missing (known descriptions then need an encoder that can re-embed them)."""
        reader = StoreReader(store_url)
        path = layout.text_array(array)
        where = reader.path(dataset, path)
        try:
            stored = reader.read_array(dataset, path)
        except StoreError:
            return cls(encoder=array, embeddings=None, where=where)
        encoder = str(stored.attrs.get("encoder", array))
        why = "the run's actions and text dimension"
        expect = Expect(shape, "f", why, f"clad-data text --dataset {dataset}")
        return cls(encoder, load_checked(reader, dataset, path, expect, None), where)


class TextEmbedder:
    """Descriptions -> float32 [n, Dt], as the store embedded its actions."""

    def __init__(self, stored: StoredText, descriptions: Sequence[str], dataset: str):
        self.stored = stored
        self.index = {d: i for i, d in reversed(list(enumerate(descriptions)))}  # first wins
        self.dataset = dataset
        self._encoder: Any = None  # MiniLM, loaded on the first new description

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        return np.stack([self._one(t) for t in texts]).astype(np.float32)

    def _one(self, text: str) -> np.ndarray:
        if text in self.index and self.stored.embeddings is not None:
            return self.stored.embeddings[self.index[text]]
        if text in self.index and self.stored.encoder != "minilm":  # minilm can re-embed it
            raise StoreError(
                self.stored.where, "no such text array: give the store the run was trained on "
                "(--store)", "text",
            )  # fmt: skip
        return self._encode(text)

    def _encode(self, text: str) -> np.ndarray:
        if self.stored.encoder != "minilm":
            raise InputError(
                text,
                f"not one of the {len(self.index)} action descriptions, and the store's text "
                f"encoder {self.stored.encoder!r} cannot embed new text (give a known description)",
                "text",
            )
        if self._encoder is None:
            try:
                from pipeline.encoders.text.base import MiniLMEncoder, TextConfig
            except ImportError as exc:
                raise InputError(
                    text, "encoding new text needs the pipeline package", "text"
                ) from exc
            self._encoder = MiniLMEncoder(TextConfig(self.dataset, encoder="minilm"))
        return self._encoder.encode([text])[0]


def load_features(value: np.ndarray | str | os.PathLike[str], m_frames: int, obs_dim: int):
    """An observation as float32 [O] from an array or a ``.npy``/``.npz`` of [O] or [M, D]."""
    where = "array" if isinstance(value, np.ndarray) else str(value)
    if isinstance(value, np.ndarray):
        array = value
    else:
        path = Path(value)
        if not path.is_file():
            raise InputError(path, "no such file", "observation")
        try:
            loaded = np.load(path, allow_pickle=False)  # never unpickle a file handed to us
        except (ValueError, EOFError, OSError, MemoryError) as exc:  # cut short, absurd shape
            reason = str(exc) or type(exc).__name__
            raise InputError(
                path, f"not a plain .npy/.npz array ({reason})", "observation"
            ) from exc
        if isinstance(loaded, np.lib.npyio.NpzFile):
            with loaded:
                if len(loaded.files) != 1:
                    raise InputError(path, f"expected one array, has {loaded.files}", "observation")
                loaded = loaded[loaded.files[0]]
        array = loaded
    array = np.asarray(array, dtype=np.float32)
    flat = array.shape == (obs_dim,)
    if flat or (array.ndim == 2 and array.shape[0] == m_frames and array.size == obs_dim):
        return array.reshape(obs_dim)
    raise InputError(
        where, f"shape {array.shape}: expected [{obs_dim}] or [{m_frames}, {obs_dim // m_frames}]",
        "observation",
    )  # fmt: skip


def check_finite(obs: np.ndarray, where: object, which: str) -> np.ndarray:
    """``obs`` when every value is finite; a NaN or inf would still give a plan, a wrong one."""
    bad = ~np.isfinite(obs)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InputError(
            where, f"{int(bad.sum())} of {obs.size} values are NaN or inf (first: {first})", which
        )
    return obs


@dataclass(frozen=True)
class EncoderSpec:
    """A visual encoder by name, with the input size and weights a store's features came from."""

    name: str
    image_size: int | None = None  # None: the encoder's native size
    weights_sha256: str | None = None  # checked against the weights loaded, when recorded

    @classmethod
    def from_params(cls, value: Any) -> EncoderSpec | None:
        """From a features stage's ``encoder`` entry: a name, or the encoder's ``describe()``."""
        if isinstance(value, str) and value:
            return cls(value)
        if isinstance(value, dict) and value.get("name"):
            size, sha = value.get("image_size"), value.get("weights_sha256")
            return cls(str(value["name"]), int(size) if size else None, sha or None)
        return None


def store_encoder(store_url: str, dataset: str) -> EncoderSpec | None:
    """The visual encoder the store's features stage used, when its manifest names one (None:
    no store, dataset or features stage here; an unreadable manifest is a ``StoreError``)."""
    record = StoreReader(store_url).manifest(dataset).get(stages.FEATURES, {})
    params = record.get("params")
    return EncoderSpec.from_params(params.get("encoder")) if isinstance(params, dict) else None


def build_encoder(spec: EncoderSpec | None, weights: Path | None, device: str, where: Path):
    """A ``pipeline.encoders.visual`` encoder for ``spec``; refuses weights other than the store's."""
    if spec is None:
        raise InputError(
            where, "images and videos need a visual encoder: pass one (--encoder NAME) or "
            "give features (.npy)", "encoder",
        )  # fmt: skip
    try:
        from pipeline.encoders.visual.base import EncoderOptions, get_encoder
    except ImportError as exc:
        raise InputError(where, "encoding pixels needs the pipeline package", "encoder") from exc
    options = EncoderOptions(weights=weights, device=device, image_size=spec.image_size)
    encoder = get_encoder(spec.name, options)
    loaded_sha = encoder.describe().get("weights_sha256")
    if spec.weights_sha256 and loaded_sha and loaded_sha != spec.weights_sha256:
        raise InputError(
            weights or spec.name, f"{spec.name} weights differ (sha256) from those the store's "
            "features were computed with", "encoder_weights",
        )  # fmt: skip
    return encoder


def encode_media(
    paths: Sequence[Path], which: str, m_frames: int, encoder: Any, hold: bool = False
) -> np.ndarray:
    """float32 [M * D] from M images, or from one clip (its first M seconds for the start).

    ``hold`` (the ``fmb`` setting): a clip gives its first (start) or last (goal) second,
    held for M frames, as the windows of that setting hold one frame.
    """
    from pipeline.encoders.visual import media

    if len(paths) == 1 and paths[0].suffix.lower() in media.VIDEO_SUFFIXES:
        seconds = list(media.video_seconds(paths[0], encoder.clip_len, encoder.image_size))
        needed = 1 if hold else m_frames
        if len(seconds) < needed:
            raise InputError(paths[0], f"{len(seconds)} s long, needs {needed}", which)
        if hold:
            seconds = [seconds[0] if which == "start" else seconds[-1]] * m_frames
        seconds = seconds[:m_frames] if which == "start" else seconds[-m_frames:]
        items = [s[0] if encoder.kind == "image" else s for s in seconds]
    else:
        if len(paths) not in (1, m_frames) or encoder.kind != "image":
            raise InputError(paths[0], f"give 1 or {m_frames} images to an image encoder", which)
        items = [media.read_image(p) for p in paths]
        items = items * m_frames if len(items) == 1 else items  # one frame held M times (fmb)
    return np.concatenate([encoder.encode(item[None])[0] for item in items]).astype(np.float32)


class TrainedPlanner:
    """A trained run, ready to plan from one start and goal at a time."""

    def __init__(
        self,
        loaded: LoadedRun,
        text: TextEmbedder,
        device: str,
        visual_encoder: EncoderSpec | None,
        encoder_weights: Path | None = None,
    ):
        self.loaded = loaded
        self.text = text
        self.device = device
        self.visual_encoder = visual_encoder
        self.encoder_weights = encoder_weights
        self._encoder: Any = None  # built on the first image or clip, then kept

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike[str],
        device: str = "auto",
        store: str | None = None,
        visual_encoder: str | None = None,
        encoder_weights: str | os.PathLike[str] | None = None,
    ) -> TrainedPlanner:
        """From a ``.pt`` file or a run directory (its best.pt, else last.pt).

        ``store`` (default: the run's) provides the stored action text embeddings and the
        visual encoder of its features stage (name, input size, weights hash), used for images
        and clips unless ``visual_encoder`` names another. ``encoder_weights``: a weights file
        for encoders without packaged weights (s3d).
        """
        from clad.training.checkpoint import RunDir, load_checkpoint, resolve_device

        path = Path(path)
        checkpoint = RunDir(path).find_checkpoint("best") if path.is_dir() else path
        device = resolve_device(device)
        loaded = load_checkpoint(checkpoint, map_location=device)
        meta = loaded.meta
        store_url = store or loaded.config.data.store
        text_shape = (len(meta.action_descriptions), int(loaded.dims.text_dim))
        stored = StoredText.read(store_url, meta.dataset, meta.text_encoder, text_shape)
        text = TextEmbedder(stored, meta.action_descriptions, meta.dataset)
        spec = store_encoder(store_url, meta.dataset)
        if visual_encoder and (spec is None or spec.name != visual_encoder):
            spec = EncoderSpec(visual_encoder)  # another encoder: its own defaults
        weights = Path(encoder_weights) if encoder_weights is not None else None
        return cls(loaded, text, device, spec, weights)

    @property
    def horizon(self) -> int:
        return int(self.loaded.dims.horizon)

    @property
    def m_frames(self) -> int:
        """M, frames per observation, as the run's windows had them (O = M * D)."""
        return int(self.loaded.meta.m_frames)

    def observation(self, value: ObsInput, which: str = "start") -> np.ndarray:
        """float32 [O] from an array, a feature file, M images or one clip."""
        dims = self.loaded.dims
        if isinstance(value, np.ndarray):
            obs = load_features(value, self.m_frames, dims.obs_dim)
            return check_finite(obs, "array", which)
        paths = [Path(value)] if isinstance(value, str | os.PathLike) else [Path(v) for v in value]
        if len(paths) == 1 and paths[0].suffix.lower() in FEATURE_SUFFIXES:
            obs = load_features(paths[0], self.m_frames, dims.obs_dim)
            return check_finite(obs, paths[0], which)
        if self._encoder is None:
            self._encoder = build_encoder(
                self.visual_encoder, self.encoder_weights, self.device, paths[0]
            )
        hold = self.loaded.meta.setting == "fmb"
        obs = encode_media(paths, which, self.m_frames, self._encoder, hold)
        if obs.shape != (dims.obs_dim,):
            raise InputError(
                paths[0], f"encoded to {obs.shape[0]} dims, the model reads {dims.obs_dim}", which
            )
        return check_finite(obs, paths[0], which)

    @torch.no_grad()
    def plan(
        self,
        start_obs: ObsInput,
        goal_obs: ObsInput,
        start_text: str,
        goal_text: str,
        sampler: str = "ddim:10",
        seed: int = 0,
    ) -> PlanResult:
        """The plan from ``start_obs`` to ``goal_obs`` given the start and goal descriptions."""
        from clad.config import SamplerSpec
        from clad.planners.base import PlanInputs

        spec = SamplerSpec.parse(sampler)
        obs = np.stack([self.observation(start_obs, "start"), self.observation(goal_obs, "goal")])
        obs_t = torch.from_numpy(obs)[None].to(self.device)  # [1, 2, O]
        text_t = torch.from_numpy(self.text([start_text, goal_text]))[None].to(self.device)
        planner = self.loaded.planner
        generator = torch.Generator(device=self.device).manual_seed(seed)
        sample = planner.sample(PlanInputs(obs_t, text_t), spec, generator)
        actions = tuple(int(a) for a in sample.actions[0].cpu())
        meta = self.loaded.meta
        task = int(sample.task[0]) if sample.task is not None else None
        return PlanResult(
            actions=actions,
            descriptions=tuple(meta.action_descriptions[a] for a in actions),
            task=task,
            task_name=meta.task_names[task] if task is not None else None,
            sampler=planner.sampler_label(spec),
            seed=seed,
        )
