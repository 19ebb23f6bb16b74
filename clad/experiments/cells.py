"""Cells: one trained run (or one baseline) of an experiment, at one dataset, horizon and seed.

A cell's directory is ``OUT/cells/<key>-<digest>``, the digest of its resolved config (the
recipe, preset and overrides applied), its evaluation protocol and the digest of the store's
windows: a finished cell (``result.json``) is skipped, an interrupted one resumes (``clad-train``
resumes ``run/checkpoints/last.pt``), and a changed store or recipe is a new directory. Its state
is ``cell.json``: running (with the process id), done, or failed with the error's line. A
process running a cell holds the directory's writer lock (``clad.training.lock``), so two
``clad-exp run`` on one ``--out`` never run a cell twice at once.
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
from clad.training.lock import DirectoryLock, RunLocked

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
    store_dataset: str = (
        ""  # the dataset's name in the store (its protocol's curation); "": dataset
    )

    @property
    def stored_as(self) -> str:
        return self.store_dataset or self.dataset

    def path(self, out: Path) -> Path:
        return out / CELLS / f"{self.key}-{self.digest[:12]}"


def grid_size(spec: ExperimentSpec) -> int:
    """How many cells ``expand`` gives, counted from the spec and its protocols alone (nothing
    resolved, no store opened: a huge grid is refused in an instant)."""
    total = 0
    for m in spec.methods:
        datasets = [d for d in m.datasets or spec.datasets if _Where.of(spec, m, d) is not None]
        total += len(datasets) * (1 if m.is_baseline else len(spec.training_seeds))
    return len(spec.horizons) * total


def expand(
    spec: ExperimentSpec, store: str, windows_of: Callable[..., str] | None = None
) -> list[Cell]:
    """The spec's cells, in the order of the tables (dataset, horizon, method, seed);
    ``windows_of(store, dataset, setting, T)`` gives the windows' digest (default: the store's)."""
    from clad.config import resolve

    cells = []
    digests: dict[tuple[str, str, int], str] = {}
    for dataset in spec.datasets:
        for horizon in spec.horizons:
            for m in spec.methods:
                if m.datasets and dataset not in m.datasets:
                    continue
                where = _Where.of(spec, m, dataset)
                if where is None:  # its protocol has no settings for this dataset
                    continue
                at = (where.store_dataset, where.setting, horizon)
                if at not in digests:
                    digests[at] = (windows_of or windows_digest)(store, *at)
                for seed in (None,) if m.is_baseline else spec.training_seeds:
                    config = None
                    if not m.is_baseline:
                        data = {"store": store, "dataset": dataset, "setting": spec.setting}
                        train = {"seed": seed, "select": m.select, "device": spec.device}
                        base = {"data": {**data, "horizon": horizon}, "train": train}
                        resolved = resolve(
                            m.method, m.preset, m.recipe, None, m.overrides, base, where.protocol
                        )
                        config = to_dict(resolved.config)
                    cells.append(_cell(spec, m, where, horizon, seed, store, digests[at], config))
    return cells


def curations_of(spec: ExperimentSpec) -> dict[str, tuple[str, ...]] | None:
    """The curations the spec's protocols read, each with its window settings (PDPP's first);
    None when no method runs under a protocol (the plain store serves them all)."""
    from clad.protocols import load_protocol

    needed: dict[str, dict[str, None]] = {}
    for m in spec.methods:
        name = spec.protocol_of(m)
        if name is None:
            needed.setdefault("pdpp", {})[spec.setting] = None
            continue
        applied = load_protocol(name).for_method(m.method)
        curation = applied.get("curation", "pdpp")
        needed.setdefault(curation, {})[applied.get("setting", spec.setting)] = None
    if not any(spec.protocol_of(m) for m in spec.methods):
        return None
    ordered = sorted(needed, key=lambda name: name != "pdpp")
    return {name: tuple(needed[name]) for name in ordered}


@dataclass(frozen=True)
class _Where:
    """What a method's protocol decides of its cells on one dataset."""

    dataset: str  # the spec's (its tables)
    store_dataset: str  # the curation's name in the store
    setting: str
    protocol: str | None
    evaluation: dict[str, Any]  # seeds, gt_ends ("both": two evaluations), variants

    @classmethod
    def of(cls, spec: ExperimentSpec, m: MethodSpec, dataset: str) -> _Where | None:
        name = spec.protocol_of(m)
        plain = {"seeds": spec.sampling_seeds, "gt_ends": m.gt_ends, "variants": []}
        if name is None:
            return cls(dataset, dataset, spec.setting, None, plain)
        from clad.protocols import load_protocol

        applied = load_protocol(name).for_method(m.method)
        if applied.protocol.datasets and dataset not in applied.protocol.datasets:
            return None
        evaluation = {
            "seeds": applied.get("sampling_seeds", spec.sampling_seeds),
            "gt_ends": applied.get("gt_ends", m.gt_ends),
            "variants": list(applied.get("metric_variants", [])),
        }
        setting = applied.get("setting", spec.setting)
        return cls(dataset, applied.store_dataset(dataset), setting, name, evaluation)


def _cell(spec, m, where: _Where, horizon, seed, store, windows, config) -> Cell:
    evaluation = {
        "seeds": where.evaluation["seeds"],
        "sampler": spec.sampler,
        "checkpoint": spec.checkpoint,
        "gt_ends": where.evaluation["gt_ends"],
        "device": spec.device,
    }
    if where.protocol is not None:  # absent otherwise: the cells of plain specs keep their digest
        evaluation |= {"protocol": where.protocol, "variants": where.evaluation["variants"]}
    # the store's URL is not in the digest: a moved store with the same windows is the same cell
    content: dict[str, Any] = {"method": _method_content(m), "config": _portable(config)}
    content |= {"evaluation": evaluation, "cell": [where.dataset, spec.setting, horizon, seed]}
    if where.store_dataset != where.dataset or where.setting != spec.setting:
        content["curation"] = [where.store_dataset, where.setting]
    config_digest = _sha(content)
    digest = _sha({**content, "windows": windows})
    key = f"{where.store_dataset}_{where.setting}_T{horizon}_{m.name}"
    key += "" if seed is None else f"_s{seed}"
    stored = "" if where.store_dataset == where.dataset else where.store_dataset
    return Cell(key, where.dataset, where.setting, horizon, m, seed, store, windows, config, evaluation, digest, config_digest, stored)  # fmt: skip


def _method_content(m: MethodSpec) -> dict[str, Any]:
    """The method's part of a cell's digest; a field at its default is left out, so that the
    cells of specs written before it existed keep their digest."""
    content = asdict(m)
    if content.get("protocol") is None:
        content.pop("protocol")
    return content


def _sha(content: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _portable(config: dict[str, Any] | None) -> dict[str, Any] | None:
    """The config as the digest takes it: no store URL or directory, nothing that changes no
    result (so the cells of earlier specs keep their digest)."""
    if config is None:
        return None
    # what changes no result leaves a cell the same cell: the thread count, where the metrics
    # go (train.loggers), how often the loss is checked, and the defaults of the fields added
    # since (the data order and the optimiser kernels of the runs before train.shuffle_buffer
    # and train.optimizer: 0, "foreach")
    before = {"shuffle_buffer": 0, "optimizer": "foreach"}
    train = {
        key: value
        for key, value in config["train"].items()
        if key not in ("threads", "loggers", "check_every")
        and not (key in before and value == before[key])
    }
    return {**config, "data": {**config["data"], "store": ""}, "train": train, "out_dir": ""}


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
    record, or the error's line when it failed (the other cells go on). The cell holds its
    directory's writer lock: a cell another process runs is left to it (state ``busy``)."""
    path = cell.path(Path(out))
    result = path / "result.json"
    if result.is_file():
        return json.loads(result.read_text())
    try:
        lock = DirectoryLock(path, f"clad-exp cell {cell.key}").acquire(0.0, "cell")
    except RunLocked as exc:
        return {"key": cell.key, "state": "busy", "error": exc.problem}
    with lock:
        if result.is_file():  # finished by the process that held it
            return json.loads(result.read_text())
        return _run_locked(cell, path, threads)


def _run_locked(cell: Cell, path: Path, threads: int) -> dict[str, Any]:
    from clad.training.threads import configure

    result = path / "result.json"
    configure(max(1, threads))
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
    common |= dict(checkpoint=ev["checkpoint"], out_dir=None)
    both = ev["gt_ends"] == "both"  # the fair protocol: every method without, then with them
    engine: list[str] = []
    try:
        if cell.config is None:
            config = EvalConfig(store=cell.store, dataset=cell.stored_as, setting=cell.setting,
                                horizons=(cell.horizon,), baselines=(m.method,),
                                gt_ends=False if both else ev["gt_ends"], **common)  # fmt: skip
        else:
            run = replace(config_from_dict(cell.config), out_dir=str(path / "run"))
            train(run, report=say)
            engine = engine_lines(run)
            config = EvalConfig(runs=(run.out_dir,), store=cell.store, baselines=(),
                                gt_ends=False if both else ev["gt_ends"], **common)  # fmt: skip
        # a planner's row first, then one per variant of its plans ("SCHEMA (argmax)")
        result, *variants = evaluate(config, report=say).results
        with_ends = None
        if both:
            ended = replace(config, gt_ends=True, gt_ends_for="all")
            with_ends = [r.to_json() for r in evaluate(ended, report=say).results]
    finally:
        log.close()
    select = "-" if cell.config is None else cell.config["train"]["select"]
    record = {
        "key": cell.key, "state": "done", "digest": cell.digest, "name": m.name,
        "dataset": cell.dataset, "setting": cell.setting, "horizon": cell.horizon,
        "seed": cell.seed, "select": select, "recipe": (cell.config or {}).get("recipe", ""),
        "engine": engine, "result": result.to_json(),
        "variants": [v.to_json() for v in variants],
    }  # fmt: skip
    if "protocol" in ev:  # plain specs' records stay as they were
        record |= {"protocol": ev["protocol"], "metric_variants": ev["variants"]}
        record |= {"store_dataset": cell.stored_as, "with_ends": with_ends}
        record |= {"select_every": _select_every(cell.config)}
    return record


def _select_every(config: dict[str, Any] | None) -> str:
    """The selection period a run used, as a protocol states it."""
    if config is None:
        return "-"
    train = config["train"]
    if train["select"] == "last":
        return "-"
    epochs = train.get("eval_every_epochs", 0)
    return f"{epochs} epochs" if epochs else f"{train['eval_every']} steps"
