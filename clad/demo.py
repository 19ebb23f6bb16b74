"""The demo: ``clad-demo`` is ``clad-exp run demo-quick`` (``--quick``) or ``clad-exp run demo``,
and the simulated store that every ``store = "simulate"`` spec trains on.

The specs (``clad/experiments/specs/demo*.toml``) hold the world's size, the methods and the CPU
budget. Under one output directory: ``<out>/store/sim`` (the release), ``<out>/store/features.zarr``
(the store), ``<out>/cells`` (each method's run and evaluation) and ``<out>/tables.md`` with
``tables.json`` and ``plots/``. Every stage resumes or is a no-op on a re-run. Numbers on the
simulated data are not comparable with the paper's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.build import BuildConfig, build
from pipeline.simulate.crosstask import SimulateConfig, SimulateResult, simulate
from schemas.layout import windows_table

if TYPE_CHECKING:
    from clad.experiments.spec import ExperimentSpec

DATASET = "crosstask"  # the simulated release is in CrossTask's layout
TEXT_NAME = "sim"  # the imported text embeddings' array name
SETTING = "kepp"
HORIZONS = (3, 4)
SPECS = {True: "demo-quick", False: "demo"}  # --quick -> its spec


@dataclass(frozen=True)
class DemoConfig:
    """Settings of one demo run."""

    out: Path = Path("demo")  # everything the demo writes goes here
    quick: bool = False  # the demo-quick spec (2 tasks x 12 videos, a short training); else demo
    seeds: int | None = None  # sampling seeds (random plans, model sampling); None: the spec's

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        if self.seeds is not None and self.seeds < 1:
            raise ValueError(f"seeds: need at least 1, got {self.seeds}")


def demo_spec(config: DemoConfig) -> ExperimentSpec:
    """The spec ``config`` runs: demo-quick or demo, with ``seeds`` sampling seeds if given."""
    from clad.experiments.spec import load_spec

    spec = load_spec(SPECS[config.quick])
    return spec if config.seeds is None else replace(spec, sampling_seeds=config.seeds)


def run_demo(
    config: DemoConfig, say: Callable[[str], None] = print, spec: ExperimentSpec | None = None
) -> Path:
    """Run the demo's spec (or ``spec``) into ``config.out`` with this process's torch threads;
    the experiment directory (``tables.md`` there)."""
    import torch

    from clad.experiments.report import run_experiment

    spec = spec or demo_spec(config)
    return run_experiment(spec, None, str(config.out), say=say, threads=torch.get_num_threads())


def banner(stage: int, total: int, title: str, say: Callable[[str], None]) -> None:
    say(f"\n== [{stage}/{total}] {title} " + "=" * max(3, 60 - len(title)))


def simulate_config(out: Path, world: Mapping[str, Any]) -> SimulateConfig:
    """The simulation settings of a spec's world (``tasks``, ``videos_per_task``, ``dim``; the
    rest the simulator's defaults), writing into ``out`` (replaced on every run)."""
    return SimulateConfig(out=out, overwrite=True, **world)


def build_store(
    out: Path,
    world: Mapping[str, Any],
    say: Callable[[str], None] = print,
    total: int = 2,
    curations: Mapping[str, tuple[str, ...]] | None = None,
) -> tuple[Path, str, dict[int, int]]:
    """The simulated release ``<out>/sim``, then its store ``<out>/features.zarr`` through
    ``pipeline.build``; (release, store URL, T -> windows). ``curations`` (name -> the window
    settings its protocols read): each built side by side (``schemas.curations``); None: the
    demo's store alone."""
    from pipeline.build import curated
    from pipeline.store import Store
    from schemas.curations import CURATIONS

    banner(1, total, "simulate the default dataset", say)
    sim = simulate(simulate_config(out / "sim", world))
    say(f"{sim.n_tasks} tasks, {sim.n_actions} actions, {sim.n_videos} videos -> {sim.out}")
    store_url = str(out / "features.zarr")
    banner(2, total, "build the store: ingest -> features -> text -> windows -> states", say)
    configs = [store_config(sim)]
    if curations:
        configs = [
            replace(curated(configs[0], CURATIONS[name]), settings=settings)
            for name, settings in curations.items()
        ]
    counts: dict[int, int] = {}
    for config in configs:
        built = build(Store(store_url), config, say)
        if config.store_name == DATASET and SETTING in config.settings:
            counts = {h: built.windows[windows_table(SETTING, h)] for h in HORIZONS}
    return sim.release_dir, store_url, counts


def store_config(sim: SimulateResult) -> BuildConfig:
    """The demo store's chain: ingest with the world's split.txt (stratified 70/30), its
    features (2 threads), its text embeddings as text/sim, kepp windows at T = 3 and 4, the
    transitions and its state descriptions as states/sim (SCHEMA reads them)."""
    from pipeline.encoders.text.base import TextConfig
    from pipeline.stages.states import StatesConfig

    text = TextConfig(DATASET, "import", name=TEXT_NAME, embeddings=sim.text_file)
    states = StatesConfig(
        DATASET, sim.descriptors_file, features=sim.state_features_file,
        indices=sim.state_indices_file, name=TEXT_NAME,
    )  # fmt: skip
    return BuildConfig(
        DATASET, sim.release_dir, sim.features_dir, text, horizons=HORIZONS, settings=(SETTING,),
        split=str(sim.out / "split.txt"), states=states, workers=2,
    )  # fmt: skip
