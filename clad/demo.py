"""The demo: simulate -> ingest -> features import -> text import -> windows -> train -> evaluate.

It calls each stage's library function (no subprocesses) on the simulated default dataset, under
one output directory: ``<out>/sim`` (the release), ``<out>/features.zarr`` (the store),
``<out>/runs/<model>_T<N>`` (CLAD and the PDPP baseline, one run per horizon) and ``<out>/eval``
(the results table and plots). Every stage resumes or is a no-op on a re-run. Numbers on the
simulated data are not comparable with the paper's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.build import BuildConfig, build
from pipeline.simulate.crosstask import SimulateConfig, SimulateResult, simulate
from schemas.layout import windows_table

DATASET = "crosstask"  # the simulated release is in CrossTask's layout
TEXT_NAME = "sim"  # the imported text embeddings' array name
SETTING = "kepp"
HORIZONS = (3, 4)

# The CPU budget of the demo's training (the whole demo must stay under 10 minutes on 2 cores):
# the ``small`` preset with fewer steps. PDPP (``--method pdpp``) is the same network without the
# constraint branch (at the CPU size: the PDPP-size U-Net of the ``pdpp`` preset needs a GPU).
TRAIN_PRESET = "small"
TRAIN_BUDGET = (
    "train.vae.steps=300",
    "train.classifier.steps=300",
    "train.diffusion.steps=1000",
    "train.diffusion.decay_every=700",
    "train.eval_every=500",
    "train.checkpoint_every=500",
)
QUICK_BUDGET = (
    "train.vae.steps=60",
    "train.classifier.steps=60",
    "train.diffusion.steps=120",
    "train.eval_every=60",
    "train.checkpoint_every=60",
)
MODELS = ("clad", "pdpp")  # the methods; each trains into runs/<method>_T<T>


@dataclass(frozen=True)
class DemoConfig:
    """Settings of one demo run."""

    out: Path = Path("demo")  # everything the demo writes goes here
    quick: bool = False  # a smaller world (2 tasks x 12 videos) and a short training
    simulate: SimulateConfig | None = None  # the world; None: the default (or quick) one
    preset: str = TRAIN_PRESET  # the clad-train preset of both models
    train_overrides: tuple[str, ...] | None = None  # None: the (quick) CPU budget
    seeds: int = 3  # evaluation seeds (random plans, model sampling)

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        if self.seeds < 1:
            raise ValueError(f"seeds: need at least 1, got {self.seeds}")

    def world(self) -> SimulateConfig:
        """The simulation settings, writing into ``<out>/sim`` (replaced on every run)."""
        if self.simulate is not None:
            return replace(self.simulate, out=self.out / "sim", overwrite=True)
        if self.quick:
            return SimulateConfig(out=self.out / "sim", overwrite=True, tasks=2, videos_per_task=12)
        return SimulateConfig(out=self.out / "sim", overwrite=True)


@dataclass(frozen=True)
class DemoResult:
    """What the demo built."""

    release: Path
    store: str
    windows: dict[int, int]  # T -> windows
    report: Path  # the results table (Markdown)


def banner(stage: int, total: int, title: str, say: Callable[[str], None]) -> None:
    say(f"\n== [{stage}/{total}] {title} " + "=" * max(3, 60 - len(title)))


def run_demo(config: DemoConfig, say: Callable[[str], None] = print) -> DemoResult:
    """Build the store from a simulated release, train CLAD and PDPP on it, evaluate them."""
    total = 4
    release, store_url, counts = build_store(config, say, total)
    banner(3, total, f"train CLAD and PDPP ({config.preset} preset, CPU)", say)
    runs = [_train(config, store_url, name, h, say) for h in HORIZONS for name in MODELS]
    banner(4, total, "evaluate on the test split", say)
    report = _evaluate(config, store_url, runs, say)
    return DemoResult(release=release, store=store_url, windows=counts, report=report)


def build_store(
    config: DemoConfig, say: Callable[[str], None] = print, total: int = 2
) -> tuple[Path, str, dict[int, int]]:
    """Stages 1-2: the simulated release, then its store ``<out>/features.zarr`` through
    ``pipeline.build`` (``clad-exp run demo`` builds it so too); (release, store URL, T -> windows)."""
    from pipeline.store import Store

    banner(1, total, "simulate the default dataset", say)
    sim = simulate(config.world())
    say(f"{sim.n_tasks} tasks, {sim.n_actions} actions, {sim.n_videos} videos -> {sim.out}")
    store_url = str(config.out / "features.zarr")
    banner(2, total, "build the store: ingest -> features -> text -> windows -> states", say)
    built = build(Store(store_url), store_config(sim), say)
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


def _train(
    config: DemoConfig, store_url: str, name: str, horizon: int, say: Callable[[str], None]
) -> Path:
    """Train one model at one horizon into ``<out>/runs/<name>_T<horizon>`` (resumes)."""
    from clad.config import build_config
    from clad.training.loop import train

    run_dir = config.out / "runs" / f"{name}_T{horizon}"
    data = {"store": store_url, "dataset": DATASET, "setting": SETTING, "horizon": horizon}
    budget = config.train_overrides
    if budget is None:
        budget = QUICK_BUDGET if config.quick else TRAIN_BUDGET
    overrides = ("train.device='cpu'", *budget)
    run = build_config(
        config.preset,
        overrides=overrides,
        base={"data": data, "out_dir": str(run_dir)},
        method=name,
    )
    say(f"-- {name} T={horizon} -> {run_dir}")
    train(run, report=say)  # reports the sizes, progress and the selected checkpoint
    return run_dir


def _evaluate(
    config: DemoConfig, store_url: str, runs: list[Path], say: Callable[[str], None]
) -> Path:
    """CLAD, PDPP and the baselines on the test windows: the table and plots."""
    from clad.evaluation.evaluate import EvalConfig, evaluate
    from clad.evaluation.report import render_markdown

    out_dir = config.out / "eval"
    eval_config = EvalConfig(
        runs=tuple(str(r) for r in runs), store=store_url, dataset=DATASET, setting=SETTING,
        horizons=HORIZONS, seeds=config.seeds, device="cpu", out_dir=str(out_dir),
    )  # fmt: skip
    say(render_markdown(evaluate(eval_config, report=say)))
    say(f"report: {out_dir / 'report.md'}, plots: {out_dir / 'plots'}")
    return out_dir
