"""``clad-data prepare``: from nothing to a ready store of one dataset, through the usual stages.

The stages are the ones a user would chain by hand, called as library functions:
``fetch`` (``pipeline.fetch.fetcher``) -> ``ingest`` (PDPP split) -> ``features import`` ->
``text`` -> ``windows`` + the materialised arrays, for both settings (pdpp, kepp) and the
paper's horizons of the dataset (the registry's: CrossTask T = 3..6, COIN and NIV T = 3..4).
Each stage keeps its own idempotence (manifest digests), so a re-run redoes only what changed
and, when nothing did, says so. A setting's horizons go through one ``run_windows`` call, as
``clad-data windows --T 3-6`` does: every horizon's preconditions are checked before the first
write. Each stage takes the dataset's writer lock, waiting up to ``wait`` seconds for another
writer.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.fetch.download import DownloadOptions
from pipeline.fetch.extract import Limits
from pipeline.fetch.fetcher import FetchConfig, fetch_dataset, locate
from pipeline.fetch.registry import load_registry
from schemas import InputError
from schemas.layout import DEFAULT_STORE

SETTINGS = ("pdpp", "kepp")
TEXT_ENCODERS = ("minilm", "s3d", "import")
S3D = "s3d"  # the registry entry holding the S3D weights and word dictionary


@dataclass(frozen=True)
class PrepareConfig:
    """Settings of one ``clad-data prepare`` run."""

    dataset: str
    raw_dir: Path = Path("clad-raw")  # the fetch download directory
    store: str = DEFAULT_STORE
    text_encoder: str = "minilm"  # one of TEXT_ENCODERS; minilm works offline
    text_embeddings: Path | None = None  # import: .npz with ids + emb
    settings: tuple[str, ...] = SETTINGS
    horizons: tuple[int, ...] | None = None  # None: the registry's (the paper's) horizons
    workers: int | None = None  # features import threads; None: one per core
    wait: float = 0.0  # seconds a stage waits for another writer's lock, then refuses
    mirrors: tuple[str, ...] = ()
    sources: tuple[Path, ...] = ()  # --from
    lock: Path | None = None
    registry: Path | None = None
    download: DownloadOptions = field(default_factory=DownloadOptions)
    limits: Limits = field(default_factory=Limits)

    def __post_init__(self) -> None:
        if self.text_encoder not in TEXT_ENCODERS:
            raise InputError(self.text_encoder, f"expected one of {TEXT_ENCODERS}", "encoder")
        if self.text_encoder == "import" and self.text_embeddings is None:
            raise InputError("import", "needs --text-embeddings FILE (.npz or .npy)", "encoder")

    def fetch_config(self, dataset: str) -> FetchConfig:
        return FetchConfig(
            dataset, to=Path(self.raw_dir), mirrors=self.mirrors, sources=self.sources,
            lock=self.lock, registry=self.registry, download=self.download, limits=self.limits,
        )  # fmt: skip


@dataclass(frozen=True)
class StageRun:
    """One stage of a prepare run."""

    name: str
    written: bool  # False: it was already up to date
    seconds: float
    summary: str


@dataclass(frozen=True)
class PrepareResult:
    """What a prepare run did, and what to run next."""

    dataset: str
    store: str
    stages: tuple[StageRun, ...]
    windows: dict[str, int]  # windows_<setting>_T<N> -> windows
    next_command: str

    @property
    def up_to_date(self) -> bool:
        return not any(s.written for s in self.stages)


def prepare_dataset(config: PrepareConfig, say: Callable[[str], None] = print) -> PrepareResult:
    """Fetch (if needed), ingest, import features, embed texts and build every window set."""
    from pipeline.store import Store

    sources = load_registry(config.registry).get(config.dataset)
    if sources.raw_marker is None:
        raise InputError(config.dataset, "holds model weights, not a dataset: use fetch", "DATASET")
    horizons = config.horizons or sources.horizons
    store = Store(config.store, wait=config.wait)
    stages: list[StageRun] = []

    def run(name: str, step: Callable[..., tuple[bool, str]], *args) -> None:
        start = time.perf_counter()
        written, summary = step(*args)
        stages.append(StageRun(name, written, time.perf_counter() - start, summary))
        state = "written" if written else "up to date"
        say(f"[{name}] {summary} ({state}, {stages[-1].seconds:.1f} s)")

    fetched: dict[str, Path] = {}
    run("fetch", _fetch, config, fetched, say)
    raw, features = locate(sources, fetched["root"])
    if features is None:
        raise InputError(fetched["root"], f"no {sources.features_dir}/ folder of feature files")
    run("ingest", _ingest, store, config.dataset, raw, say)
    run("features import", _import, store, config, features)
    text_name: list[str] = []
    run("text", _text, store, config, text_name, say)
    windows: dict[str, int] = {}
    for setting in config.settings:
        name = f"windows {setting} T={','.join(map(str, horizons))}"
        run(name, _windows, store, config, setting, horizons, text_name[0], windows)
    result = PrepareResult(
        config.dataset, config.store, tuple(stages), windows, _next_command(config, horizons)
    )
    if result.up_to_date:
        say(f"{config.dataset}: nothing to do, every stage is up to date in {config.store}")
    return result


def _fetch(config: PrepareConfig, out: dict, say) -> tuple[bool, str]:
    result = fetch_dataset(config.fetch_config(config.dataset), say=say)
    out["root"] = result.root
    return not result.up_to_date, f"{len(result.artifacts)} artifacts in {result.root}"


def _ingest(store, dataset: str, raw: Path, say) -> tuple[bool, str]:
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.ingest import run_ingest

    result = run_ingest(store, IngestConfig(dataset=dataset, raw=raw, split="pdpp"))
    if not result.up_to_date:
        for note in result.notes:
            say(f"  note: {note}")
    counts = ", ".join(f"{n} {name}" for name, n in result.counts.items())
    splits = ", ".join(f"{name} {n}" for name, n in result.splits.items())
    return not result.up_to_date, f"{counts} (splits: {splits})"


def _import(store, config: PrepareConfig, features: Path) -> tuple[bool, str]:
    from pipeline.distributed import SchedulerConfig
    from pipeline.stages.features_import import ImportConfig, import_features

    scheduler = SchedulerConfig("threads", workers=config.workers)
    # the releases lack a few videos' files; the windows stage drops them (missing_features)
    options = ImportConfig(config.dataset, features, scheduler=scheduler, allow_missing=True)
    result = import_features(store, options)
    missing = f", {len(result.missing)} without features" if result.missing else ""
    summary = (
        f"{result.with_features}/{result.n_videos} videos, {result.total_frames} frames "
        f"x {result.dim}{missing}"
    )
    return not result.skipped, summary


def _text(store, config: PrepareConfig, name_out: list, say) -> tuple[bool, str]:
    from pipeline.encoders.text import TextConfig
    from pipeline.stages.text import embed_actions

    extra = {}
    if config.text_encoder == "import":
        extra = {"embeddings": config.text_embeddings}
    elif config.text_encoder == "s3d":
        s3d = fetch_dataset(config.fetch_config(S3D), say=say).root
        extra = {"weights": s3d / "s3d_howto100m.pth", "dictionary": s3d / "s3d_dict.npy"}
    text = TextConfig(dataset=config.dataset, encoder=config.text_encoder, **extra)
    result = embed_actions(store, text)
    name_out.append(result.name)
    return not result.skipped, f"text/{result.name}: {result.n_actions} x {result.dim}"


def _windows(store, config: PrepareConfig, setting: str, horizons, text: str, out: dict):
    """Every horizon of ``setting`` in one ``run_windows`` call (all checked, then written)."""
    from pipeline.stages.windows import WindowsConfig, run_windows

    configs = [WindowsConfig(config.dataset, setting, horizon) for horizon in horizons]
    written, parts = False, []
    for result, arrays in run_windows(store, configs, text_encoder=text):
        out[result.table] = result.n_windows
        splits = ", ".join(f"{s} {v.windows}" for s, v in result.splits.items())
        parts.append(f"{result.table}: {result.n_windows} windows ({splits})")
        written |= not result.up_to_date or (arrays is not None and not arrays.skipped)
    return written, "; ".join(parts)


def _next_command(config: PrepareConfig, horizons: tuple[int, ...]) -> str:
    setting = "kepp" if "kepp" in config.settings else config.settings[0]
    horizon = min(horizons)
    extra = " --set model.diffusion.n_steps=50" if config.dataset == "niv" else ""
    return (
        f"clad-train --store {config.store} --dataset {config.dataset} --setting {setting} "
        f"--T {horizon} --preset paper --out runs/{config.dataset}_clad_{setting}_T{horizon}"
        f"{extra}"
    )
