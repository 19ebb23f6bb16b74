"""Where pipeline tasks run: local threads, local processes, or a dask.distributed cluster.

A stage hands ``Runner.map_unordered`` a module-level function and small, picklable work items,
each owning whole output regions; results come back as each finishes, so the caller records
progress after every item (what makes ``kill -9`` resumable). A task whose worker dies is retried
``MAX_RETRIES`` times; beyond that ``SchedulerError`` is one line. Details:
docs/reliability.md#resume, docs/data.md#features.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import (
    CancelledError,
    Executor,
    Future,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
    as_completed,
)
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

from schemas import CladDataError

Scheduler = Literal["threads", "processes", "distributed"]
SCHEDULERS: tuple[Scheduler, ...] = ("threads", "processes", "distributed")
MAX_RETRIES = 3  # times a lost task is resubmitted (distributed's allowed-failures default)
RESUMES = "re-run the command: it resumes from the last recorded item"


class SchedulerError(CladDataError):
    """Tasks could not run: the dask scheduler was lost, or workers kept dying."""


@dataclass(frozen=True)
class SchedulerConfig:
    """How to run a stage's tasks (not part of any stage digest: results do not depend on it)."""

    kind: Scheduler = "threads"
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
    """Runs ``fn`` over work items and yields results in completion order.

    ``make_executor`` (processes) builds a fresh pool when a dead child has broken the current
    one; ``client`` is a ``dask.distributed.Client`` at ``address``.
    """

    def __init__(
        self,
        executor: Executor | None = None,
        client: Any = None,
        make_executor: Callable[[], Executor] | None = None,
        address: str = "dask scheduler",
    ):
        self._make_executor = make_executor
        self._executor = executor if executor is not None or not make_executor else make_executor()
        self._client = client
        self._address = address
        self.restarts = 0  # pools rebuilt after a child died

    def map_unordered(self, fn: Callable[..., Any], items: Sequence[Any], *args: Any) -> Iterator:
        """``fn(item, *args)`` for every item; yields each result as soon as it is ready."""
        if not items:
            return
        if self._client is not None:
            yield from self._map_client(fn, items, args)
        else:
            yield from self._map_pool(fn, items, args)

    def _map_pool(self, fn: Callable[..., Any], items: Sequence[Any], args: tuple) -> Iterator:
        pending = dict(enumerate(items))
        for attempt in range(MAX_RETRIES + 1):
            futures = {self._pool().submit(fn, item, *args): i for i, item in pending.items()}
            try:
                for future in as_completed(futures):
                    result = future.result()
                    del pending[futures[future]]
                    yield result
                return
            except BrokenProcessPool:
                yield from _harvest(futures, pending)  # tasks that finished before the break
                if self._make_executor is None or attempt == MAX_RETRIES:
                    raise SchedulerError(
                        "--scheduler processes",
                        f"a worker process died {attempt + 1} times (killed, or out of "
                        f"memory); {len(pending)} tasks not done; {RESUMES}",
                    ) from None
                self._restart_pool(self._make_executor)
            finally:
                for future in futures:
                    future.cancel()

    def _pool(self) -> Executor:
        assert self._executor is not None  # no client: built with an executor or make_executor
        return self._executor

    def _restart_pool(self, make_executor: Callable[[], Executor]) -> None:
        self._pool().shutdown(wait=False, cancel_futures=True)
        self._executor = make_executor()
        self.restarts += 1

    def _map_client(self, fn: Callable[..., Any], items: Sequence[Any], args: tuple) -> Iterator:
        from distributed import as_completed as dask_completed
        from distributed.comm.core import CommClosedError
        from distributed.scheduler import KilledWorker

        futures = self._client.map(fn, items, *[[a] * len(items) for a in args], pure=False)
        try:
            for future in dask_completed(futures):
                yield future.result()
        except KilledWorker as exc:
            raise SchedulerError(
                self._address, f"a task lost its worker too often ({exc}); {RESUMES}"
            ) from None
        except (CommClosedError, CancelledError, TimeoutError) as exc:
            raise SchedulerError(
                self._address,
                f"lost the dask scheduler ({type(exc).__name__}); start it again, then {RESUMES}",
            ) from None
        finally:
            self._client.cancel(futures)

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)


def _harvest(futures: dict[Future, int], pending: dict[int, Any]) -> Iterator:
    """Results of the futures that completed before the pool broke (dropped from pending)."""
    for future, index in futures.items():
        finished = future.done() and not future.cancelled() and future.exception() is None
        if finished and index in pending:
            del pending[index]
            yield future.result()


@contextmanager
def runner(config: SchedulerConfig) -> Iterator[Runner]:
    """A ``Runner`` for ``config``; workers and clusters it started are closed on exit."""
    if config.kind == "threads":
        with ThreadPoolExecutor(config.n_workers) as pool:
            yield Runner(executor=pool)
    elif config.kind == "processes":
        # spawn, not fork: the parent holds zarr's event-loop thread, which fork would copy
        context = multiprocessing.get_context("spawn")
        processes = Runner(
            make_executor=lambda: ProcessPoolExecutor(config.n_workers, mp_context=context)
        )
        try:
            yield processes
        finally:
            processes.close()
    else:
        with _client(config) as client:
            yield Runner(client=client, address=config.address or "local dask cluster")


@contextmanager
def _client(config: SchedulerConfig) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    if config.address is not None:
        try:
            client = Client(config.address)
        except (OSError, TimeoutError) as exc:
            raise SchedulerError(
                config.address, f"cannot reach the dask scheduler ({exc}); start it, then re-run"
            ) from None
        with client:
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
