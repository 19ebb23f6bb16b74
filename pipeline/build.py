"""The one chain of stages from a dataset's release to a store every planner trains on.

``build`` runs ingest -> features import -> text -> windows with their materialised arrays (one
``run_windows`` call per setting: every horizon of it checked before its first write) ->
transitions -> states (when descriptions are given), each through its library function in
``pipeline.stages``. Every stage keeps its own manifest digest (an unchanged stage writes
nothing and reports ``up to date``) and takes the dataset's writer lock itself, waiting up to
``store.wait`` seconds for another writer. The chain holds no lock of its own: a stage that
finds bad input stops before it writes, so the store stays as it was. ``clad-data prepare`` is
fetch + ``build``, the demo builds its store with it, and ``clad-data windows`` is
``windows_stage`` (windows, then the transitions of the same train videos).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from schemas.curations import CURATED, Curation
from schemas.layout import HORIZONS, horizon_message

if TYPE_CHECKING:
    from pipeline.encoders.text.base import TextConfig
    from pipeline.stages.materialise import MaterialiseResult
    from pipeline.stages.states import StatesConfig, StatesResult
    from pipeline.stages.transitions import TransitionsResult
    from pipeline.stages.windows import WindowsConfig, WindowsResult
    from pipeline.store import Store

Say = Callable[[str], None]
IMPORT_SETTINGS = ("pdpp", "kepp")  # the default; fmb takes features encode, not import
BUILD_SETTINGS = ("pdpp", "kepp", "schema")


@dataclass(frozen=True)
class BuildConfig:
    """Settings of one build of one dataset (each stage's own config is made from them)."""

    dataset: str  # the reader (ingest DATASET)
    raw: Path  # the release: ingest --raw
    features: Path  # the per-video feature files: features import --from
    text: TextConfig | None  # the text stage (the windows' N_s/N_g arrays); None: no text
    horizons: tuple[int, ...]  # the windows' horizons, for every setting
    settings: tuple[str, ...] = IMPORT_SETTINGS
    split: str = "pdpp"  # ingest --split: pdpp, plate, schema, official, random[...] or a file
    states: StatesConfig | None = None  # SCHEMA's state descriptions; None: no states stage
    workers: int | None = None  # features import threads; None: one per core
    allow_missing: bool = False  # import although some videos have no feature file
    name: str | None = None  # the dataset's name in the store (ingest --name); None: dataset
    vocabulary: str | None = None  # ingest --vocabulary (CrossTask); None: the reader's default
    transitions: str = "train"  # transitions --videos: train, features or kept

    def __post_init__(self) -> None:
        if not self.settings or not self.horizons:
            raise ValueError("a build needs at least one setting and one horizon")
        for setting in self.settings:
            if setting not in BUILD_SETTINGS:
                raise ValueError(f"setting {setting!r}: expected one of {BUILD_SETTINGS}")
        for horizon in self.horizons:
            if horizon not in HORIZONS:
                raise ValueError(horizon_message(horizon))
        for part in (self.text, self.states):
            if part is not None and part.dataset != self.store_name:
                raise ValueError(
                    f"{type(part).__name__} is for {part.dataset!r}, not {self.store_name!r}"
                )

    @property
    def store_name(self) -> str:
        """The dataset's name in the store, which every stage after ingest takes."""
        return self.name or self.dataset


def curated(config: BuildConfig, curation: Curation) -> BuildConfig:
    """``config`` (PDPP's curation, as prepare and the demo make it) as ``curation``: its store
    name, vocabulary, settings and transitions, and its split lists, except that the pdpp
    curation keeps ``config.split`` (prepare's PDPP lists, the simulated release's split file);
    the text and states stages follow the store name (no text where the curation has none)."""
    if config.dataset not in CURATED:
        raise ValueError(f"{config.dataset}: curations exist for {', '.join(CURATED)} only")
    name = curation.store_name(config.dataset)
    text = replace(config.text, dataset=name) if config.text and curation.text else None
    states = replace(config.states, dataset=name) if config.states else None
    split = config.split if curation.name == "pdpp" else curation.splits[config.dataset]
    return replace(
        config, name=None if name == config.dataset else name, split=split, text=text,
        states=states, settings=curation.settings, transitions=curation.transitions,
        vocabulary=curation.vocabularies.get(config.dataset),
    )  # fmt: skip


@dataclass(frozen=True)
class StageRun:
    """One stage of a build (or of a prepare run)."""

    name: str
    written: bool  # False: it was already up to date
    seconds: float
    summary: str


@dataclass(frozen=True)
class BuildResult:
    """What a build did."""

    dataset: str
    stages: tuple[StageRun, ...]
    windows: dict[str, int]  # windows_<setting>_T<N> -> windows

    @property
    def up_to_date(self) -> bool:
        return not any(s.written for s in self.stages)


@dataclass(frozen=True)
class WindowsStage:
    """``clad-data windows``: every horizon's tables and arrays, then the transitions."""

    windows: tuple[tuple[WindowsResult, MaterialiseResult | None], ...]
    transitions: TransitionsResult


def run_stage(
    name: str, step: Callable[[], tuple[bool, str]], say: Say, done: list[StageRun]
) -> None:
    """Run one stage, time it, append its ``StageRun`` to ``done`` and say one line."""
    start = time.perf_counter()
    written, summary = step()
    done.append(StageRun(name, written, time.perf_counter() - start, summary))
    state = "written" if written else "up to date"
    say(f"[{name}] {summary} ({state}, {done[-1].seconds:.1f} s)")


def build(store: Store, config: BuildConfig, say: Say = print) -> BuildResult:
    """Run the chain on ``store`` for ``config.store_name``; one line per stage through ``say``."""
    done: list[StageRun] = []
    windows: dict[str, int] = {}
    run_stage("ingest", lambda: _ingest(store, config, say), say, done)
    run_stage("features import", lambda: _import(store, config), say, done)
    if config.text is not None:
        text = config.text
        run_stage("text", lambda: _text(store, text), say, done)
    horizons = ",".join(map(str, config.horizons))
    for setting in config.settings:
        step = _windows_step(store, config, setting, windows)
        run_stage(f"windows {setting} T={horizons}", step, say, done)
    run_stage("transitions", lambda: _transitions(store, config), say, done)
    if config.states is not None:
        states = config.states
        run_stage(f"states {states.array_name}", lambda: _states(store, states), say, done)
    return BuildResult(config.store_name, tuple(done), windows)


def windows_stage(
    store: Store,
    configs: list[WindowsConfig],
    text_encoder: str | None = None,
    transitions: str = "train",
) -> WindowsStage:
    """Every horizon of ``configs`` (all checked before the first write, see ``run_windows``),
    then the transitions table of the ``transitions`` train videos (KEPP's graph, SCHEMA's
    matrix)."""
    from pipeline.stages.transitions import build_transitions
    from pipeline.stages.windows import run_windows

    done = run_windows(store, configs, text_encoder)
    return WindowsStage(tuple(done), build_transitions(store, configs[0].dataset, transitions))


def _ingest(store: Store, config: BuildConfig, say: Say) -> tuple[bool, str]:
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.ingest import run_ingest

    options = {"vocabulary": config.vocabulary} if config.vocabulary else {}
    ingest = IngestConfig(
        config.dataset, config.raw, split=config.split, options=options, name=config.name
    )
    result = run_ingest(store, ingest)
    if not result.up_to_date:
        for note in result.notes:
            say(f"  note: {note}")
    counts = ", ".join(f"{n} {name}" for name, n in result.counts.items())
    splits = ", ".join(f"{name} {n}" for name, n in result.splits.items())
    return not result.up_to_date, f"{counts} (splits: {splits})"


def _import(store: Store, config: BuildConfig) -> tuple[bool, str]:
    from pipeline.distributed import SchedulerConfig
    from pipeline.stages.features_import import ImportConfig, import_features

    scheduler = SchedulerConfig("threads", workers=config.workers)
    options = ImportConfig(
        config.store_name, config.features, scheduler=scheduler, allow_missing=config.allow_missing
    )
    result = import_features(store, options)
    missing = f", {len(result.missing)} without features" if result.missing else ""
    summary = (
        f"{result.with_features}/{result.n_videos} videos, {result.total_frames} frames "
        f"x {result.dim}{missing}"
    )
    return not result.skipped, summary


def _text(store: Store, config: TextConfig) -> tuple[bool, str]:
    from pipeline.stages.text import embed_actions

    result = embed_actions(store, config)
    return not result.skipped, f"text/{result.name}: {result.n_actions} x {result.dim}"


def _windows_step(
    store: Store, config: BuildConfig, setting: str, out: dict[str, int]
) -> Callable[[], tuple[bool, str]]:
    """Every horizon of ``setting`` in one ``run_windows`` call (all checked, then written)."""
    from pipeline.stages.windows import WindowsConfig, run_windows

    def step() -> tuple[bool, str]:
        configs = [WindowsConfig(config.store_name, setting, h) for h in config.horizons]
        written, parts = False, []
        text = config.text.array_name if config.text is not None else None
        for result, arrays in run_windows(store, configs, text):
            out[result.table] = result.n_windows
            splits = ", ".join(f"{s} {v.windows}" for s, v in result.splits.items())
            parts.append(f"{result.table}: {result.n_windows} windows ({splits})")
            written |= not result.up_to_date or (arrays is not None and not arrays.skipped)
        return written, "; ".join(parts)

    return step


def _transitions(store: Store, config: BuildConfig) -> tuple[bool, str]:
    from pipeline.stages.transitions import build_transitions

    done = build_transitions(store, config.store_name, config.transitions)
    return not done.skipped, transitions_summary(done)


def transitions_summary(done: TransitionsResult) -> str:
    return f"transitions: {done.n_pairs} pairs, {done.n_self_loops} self-loops"


def _states(store: Store, config: StatesConfig) -> tuple[bool, str]:
    from pipeline.stages.states import import_states

    done = import_states(store, config)
    return not done.skipped, _states_summary(done)


def _states_summary(done: StatesResult) -> str:
    """``states/<name>: A actions x 6 x D from R task-steps (...)``, as ``clad-data states``."""
    unnamed = f", {len(done.unnamed)} used by no task" if done.unnamed else ""
    return (
        f"states/{done.name}: {done.n_actions} actions x 6 x {done.dim} from "
        f"{done.n_task_steps} task-steps (vocabulary {done.vocabulary}: {done.n_merged} "
        f"actions of several{unnamed}; {done.source})"
    )
