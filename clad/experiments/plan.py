"""``clad-exp run SPEC --dry-run``: the cells a run would train, resume or skip, writing nothing.

Each cell is listed with its state (done: a ``result.json``; would resume: a ``last.pt`` of an
unfinished run; would run again: a failed cell; would run), its protocol, curation (the store
dataset and window setting it reads) and its training steps. Where it is cheap, a cell of a CPU
preset (``tiny``, ``small``) that would train on the CPU is timed by the CPU guard's probe
(``clad.training.probe``: 2 steps a stage, once per distinct training config), and its time is
estimated from its steps; validation and evaluation are not counted, and a full-size cell is
not probed (clad-train's CPU guard estimates it when it starts).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clad.config import CPU_PRESETS, ConfigError, config_from_dict
from clad.experiments.cells import Cell, expand, read_state, windows_digest
from clad.experiments.spec import ExperimentSpec, load_spec
from clad.training.probe import duration
from schemas import CladDataError


@dataclass(frozen=True)
class CellPlan:
    cell: Cell
    state: (
        str  # "done", "running" (another process), "would resume", "would run again", "would run"
    )
    steps: int | None  # training steps of every stage; None: a baseline, or not known
    seconds: float | None  # the estimated training time; None: not estimated
    note: str = ""  # why there is no estimate, or the failed cell's error


@dataclass(frozen=True)
class ExperimentPlan:
    spec: ExperimentSpec
    out: Path
    store: str
    store_note: str  # "" or what a run would build first
    cells: tuple[CellPlan, ...]

    @property
    def grid(self) -> str:
        spec = self.spec
        trained = [m for m in spec.methods if not m.is_baseline]
        return (
            f"{len(spec.datasets)} datasets x {len(spec.horizons)} horizons x "
            f"{len(trained)} trained methods x {len(spec.training_seeds)} training seeds + "
            f"{len(spec.methods) - len(trained)} baselines"
        )


def plan_experiment(
    spec: str | ExperimentSpec, store: str | None, out_dir: str | None, probe: bool = True
) -> ExperimentPlan:
    """What ``run_experiment`` would do with the same arguments, without doing any of it."""
    from clad.experiments.report import prepare_store

    spec = spec if isinstance(spec, ExperimentSpec) else load_spec(spec)
    out = Path(out_dir or f"experiments/{spec.name}")
    note, windows_of = "", windows_digest
    if spec.simulated:
        if store:
            raise ConfigError(f"spec {spec.name}: builds its own store (store = 'simulate')")
        url = str(out / "store" / "features.zarr")  # where prepare_store's build puts it
        windows_of = _built_or_not
        if not Path(url).exists():
            note = f"the simulated store {url} would be built first (no estimate before it is)"
            windows_of, probe = (lambda *_: ""), False
        else:
            note = f"the simulated store {url} (rebuilt only if the spec's world changed)"
    else:
        url = prepare_store(spec, store, out, lambda _: None)  # --store: checked, nothing built
    cells = expand(spec, url, windows_of=windows_of)
    timed: dict[str, dict[str, tuple[int, float | None]]] = {}
    return ExperimentPlan(spec, out, url, note, tuple(_plan(c, out, probe, timed) for c in cells))


def _built_or_not(store: str, dataset: str, setting: str, horizon: int) -> str:
    """The windows' digest in a simulated store built before; "" (every cell to run) where a
    curation or horizon the spec now asks for is not in it yet."""
    try:
        return windows_digest(store, dataset, setting, horizon)
    except CladDataError:
        return ""


def _plan(
    cell: Cell, out: Path, probe: bool, timed: dict[str, dict[str, tuple[int, float | None]]]
) -> CellPlan:
    path = cell.path(out)
    state = read_state(path)
    if (path / "result.json").is_file():
        return CellPlan(cell, "done", None, None)
    if state.get("state") == "running":
        return CellPlan(cell, "running", None, None, f"process {state.get('pid')}")
    if state.get("state") == "failed":
        status, note = "would run again", f"failed before: {state.get('error', '')}"
    elif (path / "run" / "checkpoints" / "last.pt").is_file():
        status, note = "would resume", ""
    else:
        status, note = "would run", ""
    if cell.config is None:
        return CellPlan(cell, status, None, None, note or "a baseline: evaluation only")
    steps = _config_steps(cell.config)
    if not probe or not _cheap(cell.config):
        why = "not probed (a full-size model, or not on the CPU)" if probe else ""
        return CellPlan(cell, status, steps, None, note or why)
    key = json.dumps({**cell.config, "train": {**cell.config["train"], "seed": 0}}, sort_keys=True)
    if key not in timed:  # one probe per training config: the seeds train alike
        from clad.training.probe import probe_config

        timed[key] = probe_config(config_from_dict(cell.config))
    stages = timed[key]
    known = [s for _, s in stages.values() if s is not None]
    mean = sum(known) / len(known) if known else 0.0
    total = sum(n * (s if s is not None else mean) for n, s in stages.values())
    return CellPlan(cell, status, sum(n for n, _ in stages.values()), total, note)


def _cheap(config: dict[str, Any]) -> bool:
    """A CPU preset training on the CPU: its probe takes seconds."""
    device = config["train"].get("device", "auto")
    return config["preset"] in CPU_PRESETS and (device == "cpu" or not _has_gpu())


def _has_gpu() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def _config_steps(config: dict[str, Any]) -> int | None:
    """The stages' steps as the config gives them; None when a stage counts epochs (SCHEMA's:
    their steps depend on the train windows)."""
    stages = [v for v in config["train"].values() if isinstance(v, dict)]
    if any("epochs" in s for s in stages):
        return None
    return sum(int(s["steps"]) for s in stages if "steps" in s) or None


def render_plan(plan: ExperimentPlan, say: Callable[[str], None] = print) -> None:
    """One line a cell, then the totals; says that nothing was written."""
    cells = plan.cells
    say(f"spec {plan.spec.name}: {len(cells)} cells ({plan.grid}) into {plan.out}")
    say(f"store: {plan.store_note or plan.store}")
    width = max((len(c.cell.key) for c in cells), default=4)
    say(f"  {'state':<16} {'cell':<{width}}  {'protocol':<16} {'curation':<24} {'steps':>8}  time")
    for c in cells:
        curation = f"{c.cell.stored_as}/{c.cell.setting}"
        protocol = c.cell.evaluation.get("protocol", "-")
        steps = "-" if c.steps is None else f"{c.steps:,}"
        time = "-" if c.seconds is None else f"~{duration(c.seconds)}"
        note = f"  ({c.note})" if c.note else ""
        say(f"  {c.state:<16} {c.cell.key:<{width}}  {protocol:<16} {curation:<24} {steps:>8}  "
            f"{time}{note}")  # fmt: skip
    counts: dict[str, int] = {}
    for c in cells:
        counts[c.state] = counts.get(c.state, 0) + 1
    say("total: " + ", ".join(f"{n} {state}" for state, n in counts.items()))
    todo = [c for c in cells if c.state.startswith("would") and c.cell.config is not None]
    timed = [c.seconds for c in todo if c.seconds is not None]
    if timed:
        say(
            f"estimated training time of {len(timed)} of the {len(todo)} cells to train: "
            f"~{duration(sum(timed))} one after another (a 2-step probe a stage on this CPU; "
            "validation, evaluation and a resumed cell's done steps not taken out)"
        )
    say("dry run: nothing trained, evaluated or written")
