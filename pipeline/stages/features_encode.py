"""``features encode``: compute per-video features from pixels, then store them as an import.

The media of a video: a video file, a folder of images or an FMB episode. Each video is encoded
into ``<work dir>/<feature_stem>.npy`` (an interrupted run encodes only what is missing), then
``import_features`` writes them as it writes released features. Details: docs/data.md#features.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from pipeline.distributed import SchedulerConfig, runner
from pipeline.encoders.visual.base import EncoderOptions, VisualEncoder, get_encoder
from pipeline.encoders.visual.media import VIDEO_SUFFIXES, image_files, read_image
from pipeline.stages.features_import import STAGE, ImportConfig, import_features
from pipeline.store import StageRecord, Store
from schemas import InputError, layout, stages

MediaKind = Literal["video", "frames", "episode"]


@dataclass(frozen=True)
class EncodeConfig:
    """Settings of one ``features encode`` run (``params()`` goes into the manifest)."""

    dataset: str
    source: Path  # --from: videos, image folders or FMB episodes
    encoder: str = "efficientnet-lite0"
    options: EncoderOptions = field(default_factory=EncoderOptions)
    camera: str = "side_1"  # FMB episodes: the stream obs/<camera> to encode
    batch_size: int = 64  # frames (image encoders) or clips (video encoders) per forward pass
    videos_per_task: int = 4
    chunk_frames: int = 128
    shard_frames: int = 16384
    work_dir: Path | None = None  # staged per-video features; None: inside a local store
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    allow_missing: bool = False  # encode although some videos have no media (else an error)

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.videos_per_task < 1:
            raise ValueError("batch_size and videos_per_task must be at least 1")

    def params(self, encoder: VisualEncoder) -> dict[str, Any]:
        return {
            "encoder": encoder.describe(),
            "camera": self.camera,
            "chunk_frames": self.chunk_frames,
            "shard_frames": self.shard_frames,
        }


@dataclass(frozen=True)
class EncodeResult:
    dataset: str
    encoder: str
    n_videos: int
    with_features: int  # videos that had media
    total_frames: int
    dim: int
    missing: tuple[str, ...]  # video ids without media
    encoded: int  # videos encoded in this run (the rest were staged by an interrupted one)
    skipped: bool = False  # already up to date


@dataclass(frozen=True)
class Media:
    kind: MediaKind
    path: str


@dataclass(frozen=True)
class Job:
    """One task: encode these videos (small, pickled to workers)."""

    items: tuple[tuple[str, Media], ...]  # (feature_stem, media)
    encoder: str
    options: EncoderOptions
    camera: str
    batch_size: int
    out_dir: str


def encode_features(store: Store, config: EncodeConfig) -> EncodeResult:
    """Encode the media under ``config.source`` into ``store`` (see the module docstring)."""
    with store.writing(config.dataset, STAGE):
        return _encode_features(store, config)


def _encode_features(store: Store, config: EncodeConfig) -> EncodeResult:
    videos = store.read_table(config.dataset, "videos")
    stems = videos.column("feature_stem").to_pylist()
    media = match_media(Path(config.source), stems, videos.column("source").to_pylist())
    _check_missing(config, stems, media)
    encoder = _encoder(config.encoder, config.options)
    _check_kinds(encoder, media, videos.column("fps").to_pylist(), config)
    with runner(config.scheduler) as run:
        hashes = _hash_media(run, [m for m in media if m is not None])
    record = StageRecord(
        STAGE,
        inputs={_rel(m, config.source): hashes[m.path] for m in media if m is not None},
        params=config.params(encoder),
        upstream=_upstream(store, config.dataset),
        outputs=(layout.FEATURES, layout.OFFSETS, "videos", "steps"),
    )
    if store.is_current(config.dataset, record):
        report = store.manifest(config.dataset)[STAGE]["report"]
        return _result(config, report, encoded=0, skipped=True)
    work = _work_dir(store, config, record.digest)
    encoded = _encode_all(config, work, stems, media)
    imported = import_features(
        store,
        ImportConfig(
            config.dataset,
            work,
            dim=encoder.dim,
            chunk_frames=config.chunk_frames,
            shard_frames=config.shard_frames,
            scheduler=config.scheduler,
            allow_missing=config.allow_missing,
        ),
    )
    entry = store.manifest(config.dataset)[STAGE]
    report = {**entry["report"], "encoded_from": "media"}
    report["hash"] = "sha256 of each whole media file"
    store.commit(config.dataset, replace(record, report=report, checksums=entry["checksums"]))
    shutil.rmtree(work, ignore_errors=True)
    with contextlib.suppress(OSError):  # the staging parent, when nothing else waits there
        work.parent.rmdir()
    return _result(config, report, encoded=encoded, skipped=False, dim=imported.dim)


def _check_missing(config: EncodeConfig, stems: list[str], media: list) -> None:
    missing = [stem for stem, m in zip(stems, media, strict=True) if m is None]
    if missing and not config.allow_missing:
        raise InputError(
            config.source,
            f"{len(missing)} of {len(stems)} videos have no video, image folder or episode, "
            f"e.g. {missing[0]}: pass --allow-missing to encode the others",
            "--from",
        )


# -- matching ------------------------------------------------------------------------------
def match_media(source: Path, stems: list[str], sources: list[str]) -> list[Media | None]:
    """Per video row: its media (see the module docstring), or None."""
    if not source.is_dir():
        raise InputError(source, "not a directory of videos, image folders or episodes", "--from")
    found = [_find(source, stem, rel) for stem, rel in zip(stems, sources, strict=True)]
    if not any(found):
        raise InputError(source, "no video, image folder or episode matches any video", "--from")
    return found


def _find(source: Path, stem: str, rel: str) -> Media | None:
    for suffix in VIDEO_SUFFIXES:
        if (source / f"{stem}{suffix}").is_file():
            return Media("video", str(source / f"{stem}{suffix}"))
    folder = source / stem
    if folder.is_dir() and image_files(folder):
        return Media("frames", str(folder))
    for episode in (source / f"{stem}.npy", source / rel):
        if episode.suffix == ".npy" and episode.is_file():
            return Media("episode", str(episode))
    return None


def _rel(media: Media, source: Path) -> str:
    return Path(media.path).relative_to(source).as_posix()


def _check_kinds(encoder: VisualEncoder, media, fps: list[float], config: EncodeConfig) -> None:
    """A video encoder needs videos; a video file gives one feature per second."""
    for item, rate in zip(media, fps, strict=True):
        if item is None:
            continue
        if encoder.kind == "video" and item.kind != "video":
            raise InputError(
                item.path, f"{encoder.name} encodes video files; use an image encoder for frames",
                "--encoder",
            )  # fmt: skip
        if item.kind == "video" and rate != 1.0:
            raise InputError(
                item.path, f"the videos table says {rate:g} features per second; a video file "
                "is encoded at one per second", "fps",
            )  # fmt: skip


# -- hashing -------------------------------------------------------------------------------
def _hash_media(run, media: list[Media]) -> dict[str, str]:
    hashes: dict[str, str] = {}
    with tqdm(total=len(media), desc="hashing media", unit="file", disable=None) as bar:
        for path, digest in run.map_unordered(_hash_one, [m.path for m in media]):
            hashes[path] = digest
            bar.update(1)
    return hashes


def _hash_one(path: str) -> tuple[str, str]:
    """sha256 of a file, or of a folder's image files (names and contents)."""
    h = hashlib.sha256()
    files = image_files(Path(path)) if Path(path).is_dir() else [Path(path)]
    for file in files:
        h.update(file.name.encode())
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return path, h.hexdigest()


# -- encoding ------------------------------------------------------------------------------
@functools.lru_cache(maxsize=2)
def _encoder(name: str, options: EncoderOptions) -> VisualEncoder:
    """One encoder per process (threads share it): weights load once per worker."""
    return get_encoder(name, options)


def _work_dir(store: Store, config: EncodeConfig, digest: str) -> Path:
    if config.work_dir is not None:
        base = Path(config.work_dir)
    elif store.local:
        base = Path(store.path(config.dataset)) / ".encode"
    else:
        base = Path(tempfile.gettempdir()) / "clad-encode"
    work = base / digest[:16]
    work.mkdir(parents=True, exist_ok=True)
    return work


def _encode_all(config: EncodeConfig, work: Path, stems: list[str], media) -> int:
    """Encode every video not yet staged in ``work``; returns how many were encoded."""
    todo = [
        (stem, m)
        for stem, m in zip(stems, media, strict=True)
        if m is not None and not (work / f"{stem}.npy").is_file()
    ]
    size = config.videos_per_task
    jobs = [
        Job(tuple(todo[i : i + size]), config.encoder, config.options, config.camera,
            config.batch_size, str(work))
        for i in range(0, len(todo), size)
    ]  # fmt: skip
    staged = sum(m is not None for m in media) - len(todo)
    with (
        runner(config.scheduler) as run,
        tqdm(total=staged + len(todo), initial=staged, desc="encoding", unit="video",
             disable=None) as bar,
    ):  # fmt: skip
        for done in run.map_unordered(encode_job, jobs):
            bar.update(done)
    return len(todo)


def encode_job(job: Job) -> int:
    """Encode a job's videos into ``<out_dir>/<stem>.npy`` each (runs on a worker)."""
    encoder = _encoder(job.encoder, job.options)
    for stem, media in job.items:
        batches = (encoder.encode(pixels) for pixels in _pixel_batches(media, encoder, job))
        features = np.concatenate(list(batches)).astype(np.float32)
        out = Path(job.out_dir) / f"{stem}.npy"
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.save(f, features)
        os.replace(tmp, out)  # atomic: a staged file is always whole
    return len(job.items)


def _pixel_batches(media: Media, encoder: VisualEncoder, job: Job):
    """uint8 batches for ``encoder.encode``: frames [B, H, W, 3] or clips [B, L, H, W, 3]."""
    if media.kind == "video":
        from pipeline.encoders.visual.media import video_seconds

        per_second = encoder.clip_len if encoder.kind == "video" else 1
        seconds = video_seconds(Path(media.path), per_second, encoder.image_size)
        if encoder.kind == "image":  # the one frame of each second
            seconds = (s[0] for s in seconds)
        yield from _batched(seconds, job.batch_size)
    elif media.kind == "frames":
        images = (read_image(p) for p in image_files(Path(media.path)))
        yield from _batched(images, job.batch_size)
    else:
        frames = episode_frames(Path(media.path), job.camera)
        for i in range(0, len(frames), job.batch_size):
            yield frames[i : i + job.batch_size]


def _batched(items, size: int):
    batch = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield _stack(batch)
            batch = []
    if batch:
        yield _stack(batch)


def _stack(arrays: list[np.ndarray]) -> np.ndarray:
    shapes = {a.shape for a in arrays}
    if len(shapes) > 1:
        raise InputError("--from", f"images of one video differ in size: {sorted(shapes)}")
    return np.stack(arrays)


def episode_frames(path: Path, camera: str) -> np.ndarray:
    """uint8 [T, H, W, 3] of ``obs/<camera>`` in an FMB episode."""
    from pipeline.files.safe_load import load_object

    episode = load_object(path)
    if not isinstance(episode, dict):
        raise InputError(path, f"expected a dict episode, found {type(episode).__name__}")
    key = f"obs/{camera}"
    if key not in episode:
        streams = sorted(
            str(k)[4:]
            for k, v in episode.items()
            if str(k).startswith("obs/") and np.ndim(v) == 4  # camera streams [T, H, W, 3]
        )
        raise InputError(path, f"no camera stream {key}; streams: {streams}", "--camera")
    frames = np.asarray(episode[key])
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise InputError(path, f"{key} is {frames.dtype} {frames.shape}, not uint8 [T, H, W, 3]")
    return frames


# -- commit --------------------------------------------------------------------------------
def _upstream(store: Store, dataset: str) -> dict[str, str]:
    digest = store.stage_digest(dataset, stages.INGEST)
    return {stages.INGEST: digest} if digest else {}


def _result(config: EncodeConfig, report: dict, encoded: int, skipped: bool, dim=None):
    return EncodeResult(
        dataset=config.dataset,
        encoder=config.encoder,
        n_videos=report["n_videos"],
        with_features=report["with_features"],
        total_frames=report["total_frames"],
        dim=dim or report["dim"],
        missing=tuple(report["missing"]),
        encoded=encoded,
        skipped=skipped,
    )
