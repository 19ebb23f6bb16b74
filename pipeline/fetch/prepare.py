"""``clad-data prepare``: from nothing to a ready store of one dataset: fetch, then ``build``.

``fetch`` (``pipeline.fetch.fetcher``) puts the release under ``raw_dir``; ``pipeline.build``
then runs the stage chain on it: ingest (PDPP split) -> features import -> text -> windows +
their arrays for both settings (pdpp, kepp) and the paper's horizons of the dataset (the
registry's: CrossTask T = 3..6, COIN and NIV T = 3..4) -> transitions -> states, when SCHEMA's
descriptions are given. Each stage keeps its own idempotence and writer lock (``wait`` seconds
for another writer), so a re-run redoes only what changed and, when nothing did, says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.build import IMPORT_SETTINGS, BuildConfig, StageRun, build, curated, run_stage
from pipeline.fetch.download import DownloadOptions
from pipeline.fetch.extract import Limits
from pipeline.fetch.fetcher import FetchConfig, fetch_dataset, locate
from pipeline.fetch.registry import load_registry
from schemas import InputError
from schemas.curations import CURATIONS, curation
from schemas.layout import DEFAULT_STORE

if TYPE_CHECKING:
    from pipeline.encoders.text import TextConfig
    from pipeline.stages.states import StatesConfig

SETTINGS = IMPORT_SETTINGS
TEXT_ENCODERS = ("minilm", "s3d", "import")
S3D = "s3d"  # the registry entry holding the S3D weights and word dictionary
PEER_LISTS = "schema"  # the registry entry of SCHEMA's split lists and CrossTask index


@dataclass(frozen=True)
class PrepareConfig:
    """Settings of one ``clad-data prepare`` run."""

    dataset: str
    raw_dir: Path = Path("clad-raw")  # the fetch download directory
    store: str = DEFAULT_STORE
    text_encoder: str = "minilm"  # one of TEXT_ENCODERS; minilm works offline
    text_embeddings: Path | None = None  # import: .npz with ids + emb
    settings: tuple[str, ...] = SETTINGS  # of the pdpp curation
    horizons: tuple[int, ...] | None = None  # None: the registry's (the paper's) horizons
    curations: tuple[str, ...] = ("pdpp",)  # schemas.curations: each side by side in the store
    states: StatesConfig | None = None  # SCHEMA's descriptions (--states-from); None: none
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
        for name in self.curations:
            if name not in CURATIONS:
                raise InputError(name, f"expected one of {', '.join(CURATIONS)}", "curation")

    def fetch_config(self, dataset: str) -> FetchConfig:
        return FetchConfig(
            dataset, to=Path(self.raw_dir), mirrors=self.mirrors, sources=self.sources,
            lock=self.lock, registry=self.registry, download=self.download, limits=self.limits,
            wait=self.wait,  # fetch takes the dataset's download lock: the same --wait
        )  # fmt: skip


@dataclass(frozen=True)
class PrepareResult:
    """What a prepare run did, and what to run next."""

    dataset: str
    store: str
    stages: tuple[StageRun, ...]  # fetch, then the build's
    windows: dict[str, int]  # windows_<setting>_T<N> (another curation's: NAME/...) -> windows
    next_command: str

    @property
    def up_to_date(self) -> bool:
        return not any(s.written for s in self.stages)


def prepare_dataset(config: PrepareConfig, say: Callable[[str], None] = print) -> PrepareResult:
    """Fetch (if needed), then build the store: every stage up to the training windows."""
    from pipeline.store import Store

    sources = load_registry(config.registry).get(config.dataset)
    if sources.raw_marker is None:
        raise InputError(config.dataset, "holds model weights, not a dataset: use fetch", "DATASET")
    fetched: list[StageRun] = []
    roots: dict[str, Path] = {}
    run_stage("fetch", lambda: _fetch(config, config.dataset, roots, say), say, fetched)
    raw, features = locate(sources, roots[config.dataset])
    if features is None:
        raise InputError(
            roots[config.dataset], f"no {sources.features_dir}/ folder of feature files"
        )
    if config.text_encoder == S3D:
        run_stage("fetch s3d", lambda: _fetch(config, S3D, roots, say), say, fetched)
    if "schema" in config.curations:  # its split lists and task-step index (registry "schema")
        run_stage("fetch schema", lambda: _fetch(config, PEER_LISTS, roots, say), say, fetched)
    base = BuildConfig(
        config.dataset, raw, features, _text_config(config, roots.get(S3D)),
        horizons=config.horizons or sources.horizons, states=config.states,
        workers=config.workers,
        allow_missing=True,  # the releases lack a few videos' files: windows drops them
    )  # fmt: skip
    stages, windows = list(fetched), dict[str, int]()
    for name in config.curations:
        build_config = curated(base, curation(name))
        if name == "pdpp":
            build_config = replace(build_config, settings=config.settings)
        if len(config.curations) > 1:
            say(f"== curation {name}: {build_config.store_name}")
        built = build(Store(config.store, wait=config.wait), build_config, say)
        stages += built.stages
        prefix = "" if built.dataset == config.dataset else f"{built.dataset}/"
        windows |= {f"{prefix}{table}": n for table, n in built.windows.items()}
    result = PrepareResult(
        config.dataset, config.store, tuple(stages), windows,
        _next_command(config, base.horizons),
    )  # fmt: skip
    if result.up_to_date:
        say(f"{config.dataset}: nothing to do, every stage is up to date in {config.store}")
    return result


def plan_prepare(config: PrepareConfig) -> list[str]:
    """``prepare --dry-run``: what a run would fetch and which stages of each curation are
    committed already; nothing is fetched, read beyond the records, or written. A committed
    stage is still re-checked by a real run (changed inputs make it run again)."""
    from pipeline.fetch.lockfile import LockFile
    from pipeline.fetch.place import FetchState, is_done
    from schemas import stages
    from schemas.reader import StoreReader

    registry = load_registry(config.registry)
    entries = [config.dataset] + ([S3D] if config.text_encoder == S3D else [])
    entries += [PEER_LISTS] if "schema" in config.curations else []
    lines, missing = [], 0
    for name in entries:
        fetch = config.fetch_config(name)
        records, lock = FetchState(Path(config.raw_dir), name).records(), LockFile(fetch.lock_path)
        for artifact in registry.get(name).artifacts:
            entry = lock.get(artifact.key)
            expected = artifact.sha256 or (entry.sha256 if entry else None)
            if is_done(records.get(artifact.name), expected, fetch.dataset_dir):
                lines.append(f"[fetch] {artifact.key}: up to date")
                continue
            size = artifact.size or (entry.size if entry else None)
            missing += size or 0
            known = f"{size / 1e6:,.1f} MB" if size else "size unknown until it is downloaded"
            lines.append(f"[fetch] {artifact.key}: would fetch {artifact.file} ({known})")
    reader = StoreReader(config.store)
    horizons = config.horizons or registry.get(config.dataset).horizons
    for name in config.curations:
        curated_as = curation(name)
        store_name = curated_as.store_name(config.dataset)
        settings = config.settings if name == "pdpp" else curated_as.settings
        committed = set(reader.manifest(store_name)) if store_name in reader.datasets() else set()
        chain = [stages.INGEST, stages.FEATURES]
        chain += [stages.text_stage(config.text_encoder)] if curated_as.text else []
        chain += [stages.windows_stage(s, h) for s in settings for h in horizons]
        chain += [stages.TRANSITIONS]
        chain += [stages.states_stage(config.states.array_name)] if config.states else []
        for stage in chain:
            state = (
                "committed (a real run re-checks its inputs)" if stage in committed else "would run"
            )
            lines.append(f"[{store_name}] {stage}: {state}")
    if missing:
        lines.append(
            f"to download: at least {missing / 1e9:,.2f} GB (the time depends on the network)"
        )
    return lines


def _fetch(config: PrepareConfig, name: str, roots: dict[str, Path], say) -> tuple[bool, str]:
    result = fetch_dataset(config.fetch_config(name), say=say)
    roots[name] = result.root
    return not result.up_to_date, f"{len(result.artifacts)} artifacts in {result.root}"


def _text_config(config: PrepareConfig, s3d: Path | None) -> TextConfig:
    from pipeline.encoders.text import TextConfig

    if config.text_encoder == "import":
        return TextConfig(config.dataset, "import", embeddings=config.text_embeddings)
    if s3d is not None:
        weights, dictionary = s3d / "s3d_howto100m.pth", s3d / "s3d_dict.npy"
        return TextConfig(config.dataset, "s3d", weights=weights, dictionary=dictionary)
    return TextConfig(config.dataset, config.text_encoder)


def _next_command(config: PrepareConfig, horizons: tuple[int, ...]) -> str:
    """The clad-train line to paste: the paper preset with a GPU; on a CPU-only machine the
    small one (the paper's 165 M parameters train for days on a CPU)."""
    setting = "kepp" if "kepp" in config.settings else config.settings[0]
    horizon = min(horizons)
    extra = " --set model.diffusion.n_steps=50" if config.dataset == "niv" else ""
    gpu = has_gpu()
    preset, suffix = ("paper", "") if gpu else ("small", "_small")
    note = "" if gpu else "   # no GPU here: the paper preset trains for days on a CPU"
    return (
        f"clad-train --store {config.store} --dataset {config.dataset} --setting {setting} "
        f"--T {horizon} --preset {preset} --out runs/{config.dataset}_clad_{setting}_T{horizon}"
        f"{suffix}{extra}{note}"
    )


def has_gpu() -> bool:
    """Whether torch sees a CUDA device (imported only here, when the chain is done)."""
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())
