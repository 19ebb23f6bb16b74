"""``clad-eval``'s library: test-split metrics of trained runs and of baselines, per horizon.

A run directory holds one trained model at one horizon. For every horizon evaluated, the
baselines (random plans, nearest neighbour) are computed on the same store and the same test
windows. A model samples once per seed with one generator per seed (never re-seeded per batch);
each metric is reported as the mean across seeds with a 95 % t-interval. Baselines, which cannot
read the start and goal descriptions, get the ground-truth first and last actions (the paper's
protocol, ``gt_ends``); so do the planners that are baselines (``Planner.gt_ends``: PDPP), CLAD
never does. The table says which rows had them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from clad import __version__
from clad.config import SamplerSpec
from clad.evaluation.report import EvalReport, MethodResult, summarize_plans, write_report
from clad.evaluation.untrained import NearestNeighbourPlanner, random_plans, with_gt_ends
from clad.planners.base import PlanInputs
from clad.training import threads
from clad.training.checkpoint import LoadedRun, RunDir, load_checkpoint, resolve_device
from schemas import SCHEMA_VERSION, StoreError
from schemas.layout import DEFAULT_STORE

if TYPE_CHECKING:
    from clad.data.windows import Batch, WindowStore

BASELINES = ("random", "nearest-neighbour")


@dataclass(frozen=True)
class EvalConfig:
    """Every setting of one ``clad-eval`` run (saved in the report)."""

    runs: tuple[str, ...] = ()  # run directories; each is one model at one horizon
    store: str | None = None  # default: the store the first run was trained on
    dataset: str | None = None  # needed without runs (baselines only)
    setting: str | None = None  # needed without runs
    horizons: tuple[int, ...] = ()  # default: the runs' horizons; filters the runs
    seeds: int = 5  # sampling seeds 0..seeds-1 (random plans too)
    sampler: SamplerSpec = dataclasses.field(default_factory=SamplerSpec)
    checkpoint: Literal["best", "last"] = "best"  # best.pt falls back to last.pt
    gt_ends: bool = True  # give the baselines the ground-truth first and last actions
    gt_ends_for: Literal["baselines", "all"] = "baselines"  # all: every planner, CLAD too
    baselines: tuple[str, ...] = BASELINES
    nn_distance: Literal["cosine", "l2"] = "cosine"
    split: str = "test"
    batch_size: int = 256  # windows per batch (each seed's noise is drawn per batch)
    # rows (windows x seeds) per model call when seeds share calls; 0: 256 on the CPU, where
    # larger calls measured slower (cache), 16384 on a GPU (benchmarks/inference.py)
    call_rows: int = 0
    miou_batch_size: int = 256  # batch size of the peers' batch-level mIoU column
    peer_metrics: bool = False  # report.md shows the peers' mIoUs too (report.json always has them)
    device: str = "auto"
    threads: int = 0  # torch threads; 0: as the process has them (clad-eval: the cores available)
    out_dir: str | None = "eval"  # where the report goes; None: do not write one

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ValueError(f"seeds: need at least 1, got {self.seeds}")
        if self.batch_size < 1 or self.miou_batch_size < 1:
            raise ValueError("batch_size and miou_batch_size must be >= 1")
        if self.threads < 0:
            raise ValueError(f"threads: must be >= 0, got {self.threads}")
        if self.call_rows < 0:
            raise ValueError(f"call_rows: must be >= 0, got {self.call_rows}")
        unknown = set(self.baselines) - set(BASELINES)
        if unknown:
            raise ValueError(
                f"baselines: unknown {sorted(unknown)} (known: {', '.join(BASELINES)})"
            )
        if not self.runs and not (self.dataset and self.setting and self.horizons):
            raise ValueError("without --run, give --dataset, --setting and --T for the baselines")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class ModelRun:
    """A trained run, loaded for evaluation."""

    run_dir: Path
    checkpoint: Path
    loaded: LoadedRun
    method: str  # the table label: the planner's (CLAD, PDPP, an ablation's name), made unique

    @property
    def horizon(self) -> int:
        return int(self.loaded.meta.horizon)

    @property
    def is_baseline(self) -> bool:
        """A baseline planner (PDPP) gets the GT ends under the paper's protocol."""
        return self.loaded.planner.gt_ends


def load_runs(config: EvalConfig, device: str) -> list[ModelRun]:
    """The runs of ``config`` at the horizons asked for, with unique labels."""
    runs = []
    for text in config.runs:
        run_dir = Path(text)
        checkpoint = RunDir(run_dir).find_checkpoint(config.checkpoint)
        loaded = load_checkpoint(checkpoint, map_location=device)
        if config.horizons and loaded.meta.horizon not in config.horizons:
            continue
        runs.append(ModelRun(run_dir, checkpoint, loaded, loaded.planner.label))
    _check_same_data(runs)
    labels = [(r.method, r.horizon) for r in runs]
    for run in runs:
        if labels.count((run.method, run.horizon)) > 1:
            run.method = f"{run.method} [{run.run_dir.name}]"
    return runs


def _check_same_data(runs: list[ModelRun]) -> None:
    kinds = {(r.loaded.meta.dataset, r.loaded.meta.setting) for r in runs}
    if len(kinds) > 1:
        found = ", ".join(f"{d}/{s}" for d, s in sorted(kinds))
        raise StoreError(
            runs[0].run_dir, f"one report covers one dataset/setting; got {found}", "run"
        )


@dataclass(frozen=True)
class EvalWindows:
    """The evaluated windows of one horizon, in store order (the batch-mIoU order)."""

    store: WindowStore
    batch: Batch  # all of them (a test split fits in memory: ~60 MB CrossTask)
    actions: np.ndarray  # int64 [N, T] ground truth
    task: np.ndarray  # int64 [N]

    @classmethod
    def open(
        cls, store_url: str, dataset: str, setting: str, horizon: int, split: str
    ) -> EvalWindows:
        from clad.data.windows import WindowStore

        # staleness is clad-train's gate (the checkpoint's store digest is checked against these)
        ws = WindowStore.open(store_url, dataset, setting, horizon, allow_stale=True)
        indices = ws.split(split)
        if len(indices) == 0:
            raise StoreError(
                f"{store_url}/{dataset}", f"no {split} windows at T={horizon}", "split"
            )
        batch = ws.get(indices)
        return cls(ws, batch, batch.actions.numpy(), batch.task.numpy())

    @property
    def sizes(self) -> tuple[int, int]:
        return self.store.meta.n_tasks, self.store.meta.n_actions

    def __len__(self) -> int:
        return len(self.actions)


def labelled_plans(
    run: ModelRun, windows: EvalWindows, config: EvalConfig, device: str
) -> dict[str, dict[int, np.ndarray]]:
    """Plans int64 [N, T] per label and seed: "" the planner's, then its ``variants``.

    Each seed has one generator for the whole pass (never re-seeded per batch), so a seed's
    plans depend only on the window order and the batch size. Every seed of a batch is sampled
    in as few calls as ``config.call_rows`` allows (``Planner.sample_seeds``: each seed's noise
    from its own generator, what does not depend on the noise computed once), which gives the
    plans one call per seed gave.
    """
    planner, spec = run.loaded.planner, config.sampler
    rows = config.call_rows or (16384 if str(device).startswith("cuda") else 256)
    generators = [torch.Generator(device=device).manual_seed(s) for s in range(config.seeds)]
    plans: dict[str, dict[int, list[np.ndarray]]] = {}
    starts = range(0, len(windows), config.batch_size)
    for lo in tqdm(starts, desc=f"{run.method} T={run.horizon}", leave=False):
        part = slice(lo, lo + config.batch_size)
        inputs = PlanInputs(windows.batch.obs[part].to(device), windows.batch.text[part].to(device))
        with torch.inference_mode():  # no autograd bookkeeping at all, not just no graph
            samples = planner.sample_seeds(inputs, spec, generators, rows)
        for seed, sample in enumerate(samples):
            for label, actions in {"": sample.actions, **sample.variants}.items():
                parts = plans.setdefault(label, {}).setdefault(seed, [])
                parts.append(actions.cpu().numpy().astype(np.int64))
    return {
        label: {seed: np.concatenate(parts) for seed, parts in seeds.items()}
        for label, seeds in plans.items()
    }


def nearest_neighbour_plans(windows: EvalWindows, config: EvalConfig) -> np.ndarray:
    """int64 [N, T]: the plan of the nearest train window of each evaluated window.

    Kept for the process (the last ``NN_CACHE`` of them), by the windows' digest and the
    evaluated rows: a sweep that evaluates the same windows again (``clad-exp``'s cells in one
    process) reads the train windows and computes the distances once.
    """
    ws = windows.store
    key = (ws.meta.digest, ws.dataset, ws.meta.setting, ws.meta.horizon, config.nn_distance,
           windows.batch.index.numpy().tobytes())  # fmt: skip
    if key not in _NN_PLANS:
        _NN_PLANS[key] = _nearest_neighbour_plans(windows, config)
        while len(_NN_PLANS) > NN_CACHE:
            del _NN_PLANS[next(iter(_NN_PLANS))]
    return _NN_PLANS[key].copy()


NN_CACHE = 4
_NN_PLANS: dict[tuple[object, ...], np.ndarray] = {}


def _nearest_neighbour_plans(windows: EvalWindows, config: EvalConfig) -> np.ndarray:
    ws = windows.store
    train = ws.split("train")
    if len(train) == 0:
        raise StoreError(f"{ws.store_url}/{ws.dataset}", "no train windows to copy plans from")
    step = 8192  # read the train windows in slices: one vectorised read each
    parts = [ws.get(train[i : i + step]) for i in range(0, len(train), step)]
    obs = np.concatenate([p.obs.numpy() for p in parts])
    actions = np.concatenate([p.actions.numpy() for p in parts])
    planner = NearestNeighbourPlanner(obs, actions, config.nn_distance)
    return planner.plan(windows.batch.obs.numpy()).actions


def baseline_results(windows: EvalWindows, config: EvalConfig) -> list[MethodResult]:
    """Random plans (one draw per seed) and nearest neighbour (deterministic: one 'seed')."""
    gt, horizon = windows.actions, windows.actions.shape[1]
    ends = (lambda p: with_gt_ends(p, gt)) if config.gt_ends else (lambda p: p)
    common = dict(gt_ends=config.gt_ends, sampler="-")
    results = []
    if "random" in config.baselines:
        n_actions = windows.sizes[1]
        plans = {s: ends(random_plans(len(gt), horizon, n_actions, s)) for s in range(config.seeds)}
        results.append(_summarize("random", plans, windows, config, **common))
    if "nearest-neighbour" in config.baselines:
        plans = {0: ends(nearest_neighbour_plans(windows, config))}
        label = f"nearest neighbour ({config.nn_distance})"
        results.append(_summarize(label, plans, windows, config, **common))
    return results


def _summarize(method: str, plans, windows: EvalWindows, config: EvalConfig, **kw) -> MethodResult:
    return summarize_plans(
        method, plans, windows.actions, windows.task, windows.sizes, config.miou_batch_size, **kw
    )


def run_results(
    run: ModelRun, windows: EvalWindows, config: EvalConfig, device: str
) -> list[MethodResult]:
    """A model's row, then one per variant of its plans ("SCHEMA (argmax)"), from its plans
    per seed, the GT ends applied when it is a baseline (PDPP)."""
    gt_ends = config.gt_ends and (run.is_baseline or config.gt_ends_for == "all")
    sampler = run.loaded.planner.sampler_label(config.sampler)
    rows = []
    for label, plans in labelled_plans(run, windows, config, device).items():
        if gt_ends:
            plans = {s: with_gt_ends(p, windows.actions) for s, p in plans.items()}
        method = f"{run.method} ({label})" if label else run.method
        common = dict(gt_ends=gt_ends, sampler=label or sampler, run=str(run.run_dir))
        rows.append(_summarize(method, plans, windows, config, **common))
    return rows


def _check_fits(run: ModelRun, windows: EvalWindows) -> list[str]:
    """Raise when a model cannot read these windows; return a note when the digests differ."""
    dims, meta = run.loaded.dims, windows.store.meta
    ours = (dims.n_tasks, dims.n_actions, dims.obs_dim, dims.text_dim)
    theirs = (meta.n_tasks, meta.n_actions, meta.obs_dim, meta.text_dim)
    if ours != theirs:
        raise StoreError(
            run.checkpoint,
            f"model sizes (C, A, O, Dt) {ours} do not fit the store's {theirs}",
            "dims",
        )
    if run.loaded.meta.store_digest != meta.digest:
        return [f"{run.method} T={run.horizon} was trained on other windows (digest differs)."]
    return []


def evaluate(config: EvalConfig, report: Callable[[str], None] = print) -> EvalReport:
    """Evaluate every run and the baselines per horizon; write the report to ``out_dir``."""
    if config.threads:
        threads.configure(config.threads)
    device = resolve_device(config.device)
    runs = load_runs(config, device)
    if config.runs and not runs:
        raise StoreError(config.runs[0], f"no run at T in {list(config.horizons)}", "T")
    first = runs[0].loaded if runs else None
    dataset = first.meta.dataset if first else config.dataset
    setting = first.meta.setting if first else config.setting
    assert dataset is not None and setting is not None  # EvalConfig requires both without runs
    store_url = config.store or (first.config.data.store if first else DEFAULT_STORE)
    horizons = sorted(set(config.horizons) or {r.horizon for r in runs})
    results, notes, digests = [], [], {}
    for horizon in horizons:
        windows = EvalWindows.open(store_url, dataset, setting, horizon, config.split)
        digests[horizon] = windows.store.meta.digest
        notes += [f"T={horizon} windows are stale: {link}." for link in windows.store.stale]
        for run in (r for r in runs if r.horizon == horizon):
            notes += _check_fits(run, windows)
            rows = run_results(run, windows, config, device)
            results += rows
            for row in rows:
                report(f"T={horizon} {row.method}: SR {row.metrics['sr'].format()}")
        results += baseline_results(windows, config)
    task_names = tuple(windows.store.task_names())
    out = EvalReport(
        dataset=dataset,
        setting=setting,
        store=store_url,
        split=config.split,
        miou_batch_size=config.miou_batch_size,
        task_names=task_names,
        action_names=tuple(windows.store.action_descriptions()),
        results=tuple(results),
        config=config.to_json(),
        versions=_versions(),
        store_digests=digests,
        notes=tuple(notes),
    )
    if config.out_dir:
        write_report(out, config.out_dir)
    return out


def _versions() -> dict[str, str]:
    return {
        "clad": __version__,
        "torch": str(torch.__version__),
        "numpy": np.__version__,
        "schema": SCHEMA_VERSION,
    }
