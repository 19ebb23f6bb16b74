"""The library behind ``clad-exp``: run a spec into a directory, list its cells, report it.

``OUT/experiment.json`` records the spec, the store and the cells of the last ``run`` (their
directories under ``OUT/cells``); ``status`` and ``report`` read it, so they need neither the spec
nor the store.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from clad.config import ConfigError
from clad.experiments.cells import expand, grid_size, read_state
from clad.experiments.runner import Scheduler, run_cells
from clad.experiments.spec import ExperimentSpec, load_spec
from clad.experiments.tables import build_tables, spec_digest, write_report

EXPERIMENT = "experiment.json"


def prepare_store(spec: ExperimentSpec, store: str | None, out: Path, say: Callable) -> str:
    """The spec's store: the simulated world of its ``[simulate]`` table built under
    ``OUT/store`` (every stage a no-op when done), or ``--store``."""
    if spec.simulated:
        if store:
            raise ConfigError(f"spec {spec.name}: builds its own store (store = 'simulate')")
        from clad.demo import build_store
        from clad.experiments.cells import curations_of

        curations = curations_of(spec)
        _, url, _ = build_store(out / "store", spec.world.settings(), say, curations=curations)
        return url
    if not store:
        raise ConfigError(f"spec {spec.name}: needs --store")
    return store


def any_simulated(store: str, cells: list[Any]) -> bool:
    """Whether the store says (its ingest's provenance) that any dataset the cells read was
    made by the simulator: then no published number is set beside them."""
    from schemas.reader import StoreReader

    reader = StoreReader(store)
    names = {cell.stored_as for cell in cells}
    return any(reader.provenance(name).get("simulated", False) for name in names)


def check_grid(spec: ExperimentSpec, max_cells: int | None, say: Callable[[str], None]) -> int:
    """Say the grid's size (counted from the spec alone) and refuse one of more than
    ``max_cells`` cells (None: no limit) before anything is resolved or written."""
    size = grid_size(spec)
    say(f"{spec.name}: a grid of {size} cells")
    if max_cells is not None and size > max_cells:
        raise ConfigError(
            f"spec {spec.name}: {size} cells, more than --max-cells {max_cells}: "
            "pass --yes to run them all"
        )
    return size


def unfinished_cells(out: Path) -> list[str]:
    """``key (state)`` of every cell of the experiment in ``out`` that is not done."""
    return [
        f"{key} ({state['state']})" for key, state in cell_states(out) if state["state"] != "done"
    ]


def run_experiment(
    spec: str | ExperimentSpec,
    store: str | None,
    out_dir: str | None,
    jobs: int = 1,
    scheduler: Scheduler = "local",
    address: str | None = None,
    say: Callable[[str], None] = print,
    threads: int | None = None,
    max_cells: int | None = None,
) -> Path:
    """Run every cell of the spec (a name, a file or a parsed spec) that has no result, then
    write the report; the directory. The grid's size is said first, and a grid of more than
    ``max_cells`` (None: no limit) is refused before anything is resolved or written."""
    spec = spec if isinstance(spec, ExperimentSpec) else load_spec(spec)
    check_grid(spec, max_cells, say)
    out = Path(out_dir or f"experiments/{spec.name}")
    out.mkdir(parents=True, exist_ok=True)
    url = prepare_store(spec, store, out, say)
    cells = expand(spec, url)
    for cell in cells:  # the spec's names are plain; this keeps it so whatever builds a key
        if not cell.path(out).resolve().is_relative_to(out.resolve()):
            raise ConfigError(f"spec {spec.name}: cell {cell.key!r} would leave {out}")
    experiment = {
        "spec": spec.name,
        "simulated": spec.simulated or any_simulated(url, cells),
        "store": url,
        "spec_digest": spec_digest(cells, spec.world.settings()),
        "cells": [{"key": c.key, "dir": str(c.path(out).relative_to(out))} for c in cells],
    }
    (out / EXPERIMENT).write_text(json.dumps(experiment, indent=2) + "\n")
    run_cells(cells, out, jobs, scheduler, address, threads, say)
    report_experiment(out)
    return out


def _experiment(out: Path) -> dict[str, Any]:
    path = out / EXPERIMENT
    if not path.is_file():
        raise ConfigError(f"{path}: no experiment here (clad-exp run SPEC --out {out})")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def cell_states(out: Path) -> list[tuple[str, dict[str, Any]]]:
    """(key, state) of every cell of the last run, in the spec's order."""
    return [(c["key"], read_state(out / c["dir"])) for c in _experiment(out)["cells"]]


def report_experiment(out: Path) -> dict[str, Any]:
    """Build and write ``tables.json``, ``tables.md`` and the plots from the finished cells."""
    experiment = _experiment(out)
    records = []
    for cell in experiment["cells"]:
        result = out / cell["dir"] / "result.json"
        records.append(json.loads(result.read_text()) if result.is_file() else {"state": "-"})
    tables = build_tables(
        experiment["spec"], experiment["simulated"], records, experiment["spec_digest"]
    )
    write_report(tables, out)
    return tables
