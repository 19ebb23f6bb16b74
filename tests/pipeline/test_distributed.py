"""Scale-out: a 2-worker dask LocalCluster build equals the single-process build; faults."""

from __future__ import annotations

import os
import signal
import uuid
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.cli import main
from pipeline.distributed import MAX_RETRIES, SchedulerConfig, SchedulerError, runner
from pipeline.stages.feature_copy import FileScan
from pipeline.stages.feature_units import plan_units
from pipeline.stages.features_import import ImportConfig, import_features
from pipeline.store import Store
from schemas import StoreError

LENGTHS = [50, 0, 33, 70, 5, 41, 12]


def _build(store: Store, source, scheduler: SchedulerConfig) -> tuple[np.ndarray, np.ndarray]:
    config = ImportConfig(
        "toy", source, chunk_frames=8, shard_frames=32, scheduler=scheduler, allow_missing=True
    )
    import_features(store, config)
    group = store.group("toy", mode="r")
    return group["features"][:], group["offsets"][:]


def test_two_worker_local_cluster_equals_single_process_build(tmp_path, write_files, write_tables):
    write_files(tmp_path / "feat", LENGTHS)
    stores = {name: Store(tmp_path / f"{name}.zarr") for name in ("single", "cluster")}
    for store in stores.values():
        write_tables(store, "toy", LENGTHS)
    single = _build(stores["single"], tmp_path / "feat", SchedulerConfig("threads", workers=1))
    cluster = _build(
        stores["cluster"], tmp_path / "feat", SchedulerConfig("distributed", workers=2)
    )
    for got, want in zip(cluster, single, strict=True):
        assert np.array_equal(got, want)
    videos = [s.read_table("toy", "videos") for s in stores.values()]
    assert videos[0].equals(videos[1])


def test_memory_store_refuses_process_schedulers(tmp_path, write_tables, write_files):
    store = Store(f"memory://{uuid.uuid4().hex}/s.zarr")
    write_tables(store, "toy", LENGTHS)
    write_files(tmp_path / "feat", LENGTHS)
    config = ImportConfig("toy", tmp_path / "feat", scheduler=SchedulerConfig("processes"))
    with pytest.raises(
        StoreError, match=r"\[scheduler\]: an in-memory store needs --scheduler threads"
    ):
        import_features(store, config)


def test_scheduler_config_is_checked():
    with pytest.raises(ValueError, match="expected one of"):
        SchedulerConfig("mpi")
    with pytest.raises(ValueError, match="address needs scheduler 'distributed'"):
        SchedulerConfig("threads", address="tcp://127.0.0.1:8786")


@settings(max_examples=60, deadline=None)
@given(lengths=st.lists(st.integers(0, 90), min_size=1, max_size=12), shard=st.integers(1, 64))
def test_units_own_whole_shards_and_cover_every_row_once(lengths, shard):
    if not any(lengths):
        return
    files = [f"f{i}" if n else None for i, n in enumerate(lengths)]
    scans = [FileScan(n, 8, None, None, n * 32, 0) if n else None for n in lengths]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    units = plan_units(files, scans, offsets, shard)
    assert [u.start for u in units] == list(range(0, int(offsets[-1]), shard))
    covered = np.zeros(int(offsets[-1]), dtype=int)
    for unit in units:
        assert unit.stop - unit.start <= shard and unit.start % shard == 0
        for seg in unit.segments:
            row = files.index(seg.path)
            assert seg.scan is scans[row]
            assert 0 <= seg.src_lo < seg.src_hi <= lengths[row]
            dst = unit.start + seg.dst_lo
            assert dst == offsets[row] + seg.src_lo  # lands where the offsets say
            covered[dst : dst + seg.src_hi - seg.src_lo] += 1
    assert np.all(covered == 1)


def _die_once(item: int, marker_dir: str) -> int:
    """Kill this pool child the first time item 2 runs (a lost task), then work."""
    marker = Path(marker_dir) / f"died-{item}"
    if item == 2 and not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return item * 10


def _always_die(item: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return item


def test_processes_retry_a_task_whose_child_was_killed(tmp_path):
    with runner(SchedulerConfig("processes", workers=2)) as run:
        results = sorted(run.map_unordered(_die_once, list(range(6)), str(tmp_path)))
        assert run.restarts == 1
    assert results == [0, 10, 20, 30, 40, 50]


def test_processes_give_up_after_the_retries_in_one_line():
    with runner(SchedulerConfig("processes", workers=1)) as run, pytest.raises(SchedulerError) as e:
        list(run.map_unordered(_always_die, [1, 2]))
    message = str(e.value)
    assert (
        f"died {MAX_RETRIES + 1} times" in message and "re-run the command: it resumes" in message
    )
    assert "\n" not in message


def test_an_unreachable_scheduler_is_one_line(tmp_path, write_files, write_tables):
    import dask

    write_files(tmp_path / "feat", [5])
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", [5])
    args = ["features", "import", "--dataset", "toy", "--from", str(tmp_path / "feat")]
    address = [
        "--scheduler",
        "distributed",
        "--address",
        "tcp://127.0.0.1:9",
        "--store",
        store.root,
    ]
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        result = CliRunner().invoke(main, [*args, *address])
    assert result.exit_code == 1 and "Traceback" not in result.output
    [line] = result.output.strip().splitlines()
    assert "tcp://127.0.0.1:9: cannot reach the dask scheduler" in line
    assert "features" not in store.manifest("toy")


def test_disk_full_while_writing_shards_is_one_line_and_a_rerun_resumes(
    tmp_path, monkeypatch, write_files, write_tables
):
    import errno

    from pipeline.stages import feature_units as importer

    write_files(tmp_path / "feat", [40, 30])
    store = Store(tmp_path / "s.zarr")
    write_tables(store, "toy", [40, 30])
    args = ["features", "import", "--dataset", "toy", "--from", str(tmp_path / "feat")]
    args += ["--store", store.root, "--chunk-frames", "8", "--shard-frames", "16", "--workers", "1"]
    real, calls = importer.write_unit, []

    def write_unit(unit, *rest):
        calls.append(unit.index)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device", f"{store.root}/toy/features")
        return real(unit, *rest)

    monkeypatch.setattr(importer, "write_unit", write_unit)
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1 and "Traceback" not in result.output
    [line] = result.output.strip().splitlines()
    assert "no space left on device; free space, then re-run (the stage resumes)" in line
    monkeypatch.undo()
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 0 and "2 resumed" in again.output, again.output
