"""Where pipeline tasks run: local threads, local processes, or a dask.distributed cluster.

A stage hands ``Runner.map_unordered`` a module-level function and a list of small, picklable
work items; results come back as each finishes, so the caller can record progress after every
item (that is what makes ``kill -9`` resumable). Local threads and processes use
``concurrent.futures`` (what dask's own local schedulers use underneath); ``distributed`` uses a
``dask.distributed.Client``, on the cluster at ``address`` or on a ``LocalCluster`` it starts.
Every work item must own whole output regions: the runner never splits or merges items.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

SCHEDULERS = ("threads", "processes", "distributed")


@dataclass(frozen=True)
class SchedulerConfig:
    """How to run a stage's tasks (not part of any stage digest: results do not depend on it)."""

    kind: Literal["threads", "processes", "distributed"] = "threads"
    address: str | None = None  # tcp://host:port of a running dask scheduler (distributed only)
    workers: int | None = None  # local workers; None: one per CPU core

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULERS:
            raise ValueError(f"scheduler {self.kind!r}: expected one of {SCHEDULERS}")
        if self.address is not None and self.kind != "distributed":
            raise ValueError("an address needs scheduler 'distributed'")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers {self.workers}: expected at least 1")

    @property
    def n_workers(self) -> int:
        return self.workers or os.cpu_count() or 1

    @property
    def shares_memory(self) -> bool:
        """True when tasks run in this process (so an in-memory store is visible to them)."""
        return self.kind == "threads"


class Runner:
    """Runs ``fn`` over work items and yields results in completion order."""

    def __init__(self, executor: Executor | None = None, client: Any = None):
        self._executor = executor
        self._client = client

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[Any], *args: Any) -> Iterator:
        """``fn(item, *args)`` for every item; yields each result as soon as it is ready."""
        if not items:
            return
        if self._client is not None:
            from distributed import as_completed as dask_completed

            futures = self._client.map(fn, items, *[[a] * len(items) for a in args], pure=False)
            try:
                for future in dask_completed(futures):
                    yield future.result()
            finally:
                self._client.cancel(futures)
            return
        futures = [self._executor.submit(fn, item, *args) for item in items]
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


@contextmanager
def runner(config: SchedulerConfig) -> Iterator[Runner]:
    """A ``Runner`` for ``config``; workers and clusters it started are closed on exit."""
    if config.kind == "threads":
        with ThreadPoolExecutor(config.n_workers) as pool:
            yield Runner(executor=pool)
    elif config.kind == "processes":
        # spawn, not fork: the parent holds zarr's event-loop thread, which fork would copy
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(config.n_workers, mp_context=context) as pool:
            yield Runner(executor=pool)
    else:
        with _client(config) as client:
            yield Runner(client=client)


@contextmanager
def _client(config: SchedulerConfig) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    if config.address is not None:
        with Client(config.address) as client:
            yield client
        return
    cluster = LocalCluster(
        n_workers=config.n_workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
    )
    with cluster, Client(cluster) as client:
        yield client
