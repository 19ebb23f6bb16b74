"""Running cells as independent tasks: in this process, in N local processes, or on dask.

Local: ``--jobs N`` processes (spawned: no forked torch state), each with its share of the cores
available (``clad.training.threads``) as torch threads
so N cells share the machine's cores instead of each taking all of them. Distributed: every cell
is a dask.distributed task asking for one ``GPU`` worker resource (start workers with
``--resources GPU=1``, one per GPU), so a GPU trains one cell at a time. A cell's outcome depends
only on the cell and its thread count, so every way gives the same tables.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

from clad.config import ConfigError
from clad.experiments.cells import Cell, run_cell
from clad.training.threads import share

Scheduler = Literal["local", "distributed"]
RESOURCE = "GPU"


def run_cells(
    cells: list[Cell],
    out: Path,
    jobs: int = 1,
    scheduler: Scheduler = "local",
    address: str | None = None,
    threads: int | None = None,
    say: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Run the cells that have no result yet; every cell's record, in the cells' order."""
    todo = [c for c in cells if not (c.path(out) / "result.json").is_file()]
    say(f"{len(cells)} cells: {len(cells) - len(todo)} done, {len(todo)} to run")
    threads = threads or share(0, jobs).threads
    if scheduler == "distributed":
        _on_dask(todo, out, address, threads, say)
    elif jobs <= 1:
        for cell in todo:
            _report(run_cell(cell, str(out), threads), say)
    else:
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(run_cell, cell, str(out), threads) for cell in todo]
            for future in as_completed(futures):
                _report(future.result(), say)
    return [_record(c, out) for c in cells]


def _on_dask(
    cells: list[Cell], out: Path, address: str | None, threads: int, say: Callable[[str], None]
) -> None:
    from distributed import Client, as_completed

    if not address:
        raise ConfigError("--scheduler distributed needs --address tcp://HOST:PORT")
    with Client(address) as client:
        workers = client.scheduler_info()["workers"].values()
        if not any(w.get("resources", {}).get(RESOURCE) for w in workers):
            raise ConfigError(
                f"no worker at {address} offers the {RESOURCE} resource "
                f"(start workers with --resources {RESOURCE}=1, one per GPU)"
            )
        futures = [
            client.submit(run_cell, c, str(out), threads, key=f"cell-{c.key}-{c.digest[:12]}",
                          resources={RESOURCE: 1}, pure=False)
            for c in cells
        ]  # fmt: skip
        for future in as_completed(futures):
            _report(future.result(), say)


def _report(record: dict[str, Any], say: Callable[[str], None]) -> None:
    if record.get("state") in ("failed", "busy"):
        say(f"{record['state']} {record['key']}: {record['error']}")
        return
    sr = record["result"]["metrics"]["sr"]["mean"]
    say(f"done {record['key']}: SR {sr:.1f} (selection: {record['select']})")


def _record(cell: Cell, out: Path) -> dict[str, Any]:
    result = cell.path(out) / "result.json"
    if result.is_file():
        return json.loads(result.read_text())
    from clad.experiments.cells import read_state

    return {"key": cell.key, **read_state(cell.path(out))}
