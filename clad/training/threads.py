"""How many threads torch uses, and threads that wait without spinning (fair on a busy machine).

A demo cell beside other jobs took 52 min instead of ~1 (2-6 s a step, ~0.05 s alone): torch's
OpenMP threads spin while they wait for siblings that the kernel has descheduled, and
``os.cpu_count()`` counts the machine's cores, not those this process may use. So:

- :func:`available_cores`: the cores the process may run on (``sched_getaffinity``), capped by a
  cgroup CPU quota (v2 ``cpu.max``, v1 ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``) rounded up;
- :func:`quiet_waits`: ``OMP_WAIT_POLICY=PASSIVE`` and ``KMP_BLOCKTIME=0`` (GNU and Intel
  OpenMP: sleep at once instead of spinning) unless the user set them; OpenMP reads them when
  torch loads it, so the commands call this before importing torch;
- :func:`configure`: ``torch.set_num_threads`` (and the inter-op pool, while it can still be
  set) to a given count, or to the available cores shared among ``jobs``.

``benchmarks/busy.py`` measures a training step beside a competing busy process against the
fair share.
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

CGROUP = Path("/sys/fs/cgroup")  # the kernel's own mount point, not a user path (tests pass a root)
QUIET_WAITS = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0"}


def affinity_cores() -> int:
    """The CPUs this process may run on (all of ``os.cpu_count()`` where affinity is unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def cgroup_quota(root: Path = CGROUP) -> float | None:
    """The cgroup's CPU quota in cores (``cpu.max`` "200000 100000" -> 2.0), None without one.

    v2: ``<root>/cpu.max`` of the process's own cgroup (``/proc/self/cgroup``'s "0::/path"),
    else of ``root``; v1: ``<root>/cpu/cpu.cfs_quota_us`` / ``cpu.cfs_period_us``.
    """
    for path in _v2_files(root):
        quota = parse_cpu_max(path)
        if quota is not None:
            return quota
    v1 = root / "cpu"
    return parse_cfs(v1 / "cpu.cfs_quota_us", v1 / "cpu.cfs_period_us")


def _v2_files(root: Path) -> list[Path]:
    own = []
    try:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            if line.startswith("0::"):
                own.append(root / line[3:].strip().lstrip("/") / "cpu.max")
    except OSError:
        pass
    return [*own, root / "cpu.max"]


def parse_cpu_max(path: Path) -> float | None:
    """cgroup v2 ``cpu.max``: "QUOTA PERIOD" in microseconds, or "max PERIOD" (no limit)."""
    try:
        fields = path.read_text().split()
    except OSError:
        return None
    if len(fields) != 2 or fields[0] == "max":
        return None
    return _ratio(fields[0], fields[1])


def parse_cfs(quota_path: Path, period_path: Path) -> float | None:
    """cgroup v1: ``cpu.cfs_quota_us`` (-1: no limit) over ``cpu.cfs_period_us``."""
    try:
        quota, period = quota_path.read_text().strip(), period_path.read_text().strip()
    except OSError:
        return None
    return _ratio(quota, period)


def _ratio(quota: str, period: str) -> float | None:
    try:
        q, p = int(quota), int(period)
    except ValueError:
        return None
    return q / p if q > 0 and p > 0 else None


def available_cores(root: Path = CGROUP) -> int:
    """The cores this process can use: its affinity, capped by the cgroup quota (rounded up,
    at least 1)."""
    cores = affinity_cores()
    quota = cgroup_quota(root)
    return max(1, min(cores, math.ceil(quota))) if quota is not None else cores


def quiet_waits(environ: dict[str, str] | None = None) -> dict[str, str]:
    """Set the OpenMP wait policy to sleep instead of spin where the user has not chosen one;
    returns what it set. Takes effect only before torch (its OpenMP runtime) is loaded."""
    env = os.environ if environ is None else environ
    chosen = {key: value for key, value in QUIET_WAITS.items() if key not in env}
    env.update(chosen)
    return chosen


@dataclass(frozen=True)
class ThreadPlan:
    """What :func:`configure` set: intra-op threads, of how many cores available."""

    threads: int
    available: int
    jobs: int = 1

    def describe(self) -> str:
        share = f", {self.jobs} jobs" if self.jobs > 1 else ""
        return f"torch threads {self.threads} ({self.available} cores available{share})"


def share(threads: int, jobs: int = 1, available: int | None = None) -> ThreadPlan:
    """Each of ``jobs``' share of ``threads`` (0: of the available cores), at least 1."""
    cores = available_cores() if available is None else available
    total = threads if threads > 0 else cores
    return ThreadPlan(max(1, total // max(1, jobs)), cores, jobs)


def configure(threads: int = 0, jobs: int = 1) -> ThreadPlan:
    """Give torch its share of ``threads`` (0: the available cores) among ``jobs`` as intra-op
    threads, and as many inter-op threads (torch allows that only before its first parallel
    work)."""
    import torch

    plan = share(threads, jobs)
    torch.set_num_threads(plan.threads)
    # once the inter-op pool has started (in this process) it keeps its size
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(plan.threads)
    return plan
