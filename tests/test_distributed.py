"""Scale-out: a 2-worker dask LocalCluster build equals the single-process build."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
from features_helpers import write_files, write_tables
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.distributed import SchedulerConfig
from pipeline.features.importer import ImportConfig, import_features, plan_units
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


def test_two_worker_local_cluster_equals_single_process_build(tmp_path):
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


def test_memory_store_refuses_process_schedulers(tmp_path):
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
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    units = plan_units(files, offsets, shard)
    assert [u.start for u in units] == list(range(0, int(offsets[-1]), shard))
    covered = np.zeros(int(offsets[-1]), dtype=int)
    for unit in units:
        assert unit.stop - unit.start <= shard and unit.start % shard == 0
        for seg in unit.segments:
            row = files.index(seg.path)
            assert 0 <= seg.src_lo < seg.src_hi <= lengths[row]
            dst = unit.start + seg.dst_lo
            assert dst == offsets[row] + seg.src_lo  # lands where the offsets say
            covered[dst : dst + seg.src_hi - seg.src_lo] += 1
    assert np.all(covered == 1)
