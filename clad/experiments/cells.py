"""Cells: one trained run (or one baseline) of an experiment, at one dataset, horizon and seed.

A cell's directory is ``OUT/cells/<key>-<digest>``, the digest of its resolved config (the
recipe, preset and overrides applied), its evaluation protocol and the digest of the store's
windows: a finished cell (``result.json``) is skipped, an interrupted one resumes (``clad-train``
resumes ``run/checkpoints/last.pt``), and a changed store or recipe is a new directory. Its state
is ``cell.json``: running (with the process id), done, or failed with the error's line.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from clad.config import to_dict
from clad.experiments.spec import ExperimentSpec, MethodSpec

CELLS = "cells"


@dataclass(frozen=True)
class Cell:
    """Everything a worker needs to run one cell: plain data, so it pickles to a dask worker."""

    key: str  # crosstask_kepp_T3_clad_s0
    dataset: str
    setting: str
    horizon: int
    spec_method: MethodSpec
    seed: int | None  # the training seed; None for a baseline
    store: str
    windows_digest: str
    config: dict[str, Any] | None  # the resolved RunConfig (out_dir unset); None: a baseline
    evaluation: dict[str, Any]  # seeds, sampler, checkpoint, gt_ends, device
    digest: str
    config_digest: str  # the same without the windows: what the spec and the code decide

    def path(self, out: Path) -> Path:
        return out / CELLS / f"{self.key}-{self.digest[:12]}"


def expand(
    spec: ExperimentSpec, store: str, windows_of: Callable[..., str] | None = None
) -> list[Cell]:
    """The spec's cells, in the order of the tables (dataset, horizon, method, seed);
    ``windows_of(store, dataset, setting, T)`` gives the windows' digest (default: the store's)."""
    from clad.config import resolve

    cells = []
    for dataset in spec.datasets:
        for horizon in spec.horizons:
            windows = (windows_of or windows_digest)(store, dataset, spec.setting, horizon)
            for m in spec.methods:
                if m.datasets and dataset not in m.datasets:
                    continue
                for seed in (None,) if m.is_baseline else spec.training_seeds:
                    config = None
                    if not m.is_baseline:
                        data = {"store": store, "dataset": dataset, "setting": spec.setting}
                        train = {"seed": seed, "select": m.select, "device": spec.device}
                        base = {"data": {**data, "horizon": horizon}, "train": train}
                        resolved = resolve(m.method, m.preset, m.recipe, None, m.overrides, base)
                        config = to_dict(resolved.config)
                    cells.append(_cell(spec, m, dataset, horizon, seed, store, windows, config))
    return cells


def _cell(spec, m, dataset, horizon, seed, store, windows, config) -> Cell:
    evaluation = {
        "seeds": spec.sampling_seeds,
        "sampler": spec.sampler,
        "checkpoint": spec.checkpoint,
        "gt_ends": m.gt_ends,
        "device": spec.device,
    }
    # the store's URL is not in the digest: a moved store with the same windows is the same cell
    content: dict[str, Any] = {"method": asdict(m), "config": _portable(config)}
    content |= {"evaluation": evaluation, "cell": [dataset, spec.setting, horizon, seed]}
    config_digest = _sha(content)
    digest = _sha({**content, "windows": windows})
    key = f"{dataset}_{spec.setting}_T{horizon}_{m.name}" + ("" if seed is None else f"_s{seed}")
    return Cell(key, dataset, spec.setting, horizon, m, seed, store, windows, config, evaluation, digest, config_digest)  # fmt: skip


def _sha(content: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _portable(config: dict[str, Any] | None) -> dict[str, Any] | None:
    if config is None:
        return None
    return {**config, "data": {**config["data"], "store": ""}, "out_dir": ""}


def windows_digest(store: str, dataset: str, setting: str, horizon: int) -> str:
    """The digest of the materialised windows a cell trains and is evaluated on."""
    from clad.data.windows import WindowStore

    return WindowStore.open(store, dataset, setting, horizon, allow_stale=True).meta.digest


def read_state(path: Path) -> dict[str, Any]:
    """``cell.json`` (``{"state": "pending"}`` when absent); a dead running process reads as
    interrupted."""
    file = path / "cell.json"
    if not file.is_file():
        return {"state": "pending"}
    state = json.loads(file.read_text())
    if state.get("state") == "running" and state.get("host") == socket.gethostname():
        try:
            os.kill(int(state["pid"]), 0)
        except (ProcessLookupError, PermissionError, ValueError):
            state["state"] = "interrupted"
    return state


def _write_state(path: Path, **state: Any) -> None:
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / f".cell.json.{os.getpid()}"
    tmp.write_text(json.dumps({**state, "time": round(time.time(), 3)}, indent=2) + "\n")
    os.replace(tmp, path / "cell.json")


def run_cell(cell: Cell, out: str, threads: int) -> dict[str, Any]:
    """Train (unless done) and evaluate one cell with ``threads`` torch threads; the result's
    record, or the error's line when it failed (the other cells go on)."""
    import torch

    path = cell.path(Path(out))
    result = path / "result.json"
    if result.is_file():
        return json.loads(result.read_text())
    torch.set_num_threads(max(1, threads))
    os.environ["TQDM_DISABLE"] = "1"  # progress bars of parallel cells would interleave
    _write_state(path, state="running", key=cell.key, pid=os.getpid(), host=socket.gethostname())
    try:
        record = _train_and_evaluate(cell, path)
    except Exception as exc:  # noqa: BLE001 - one failed cell must not stop the others
        line = f"{type(exc).__name__}: {exc}".splitlines()[0]
        _write_state(path, state="failed", key=cell.key, error=line)
        return {"key": cell.key, "state": "failed", "error": line}
    tmp = path / ".result.json.tmp"
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, result)
    _write_state(path, state="done", key=cell.key)
    return record


def _train_and_evaluate(cell: Cell, path: Path) -> dict[str, Any]:
    from clad.config import SamplerSpec, config_from_dict
    from clad.config.dry_run import engine_lines
    from clad.evaluation.evaluate import EvalConfig, evaluate
    from clad.training.loop import train

    log = open(path / "log.txt", "a")  # noqa: SIM115 - closed below, written by two calls

    def say(line: str) -> None:
        log.write(line + "\n")
        log.flush()

    ev, m = cell.evaluation, cell.spec_method
    common = dict(seeds=ev["seeds"], sampler=SamplerSpec.parse(ev["sampler"]), device=ev["device"])
    common |= dict(checkpoint=ev["checkpoint"], gt_ends=ev["gt_ends"], out_dir=None)
    engine: list[str] = []
    try:
        if cell.config is None:
            config = EvalConfig(store=cell.store, dataset=cell.dataset, setting=cell.setting,
                                horizons=(cell.horizon,), baselines=(m.method,), **common)  # fmt: skip
        else:
            run = replace(config_from_dict(cell.config), out_dir=str(path / "run"))
            train(run, report=say)
            engine = engine_lines(run)
            config = EvalConfig(runs=(run.out_dir,), store=cell.store, baselines=(), **common)
        # a planner's row first, then one per variant of its plans ("SCHEMA (argmax)")
        result, *variants = evaluate(config, report=say).results
    finally:
        log.close()
    select = "-" if cell.config is None else cell.config["train"]["select"]
    return {
        "key": cell.key, "state": "done", "digest": cell.digest, "name": m.name,
        "dataset": cell.dataset, "setting": cell.setting, "horizon": cell.horizon,
        "seed": cell.seed, "select": select, "recipe": (cell.config or {}).get("recipe", ""),
        "engine": engine, "result": result.to_json(),
        "variants": [v.to_json() for v in variants],
    }  # fmt: skip
