"""The store module: atomic tables, the manifest and stage digests, on disk and in memory."""

from __future__ import annotations

import uuid

import pyarrow as pa
import pytest

from pipeline.store import StageRecord, Store
from schemas import SchemaError, StoreError
from schemas.tables import TASKS


def _tasks() -> pa.Table:
    return pa.table(
        {"task_index": [0, 1], "task_key": ["a", "b"], "name": ["A", "B"]}, schema=TASKS
    )


@pytest.fixture(params=["disk", "memory"])
def store(request, tmp_path) -> Store:
    if request.param == "disk":
        return Store(tmp_path / "s.zarr")
    return Store(f"memory://{uuid.uuid4().hex}/s.zarr")


def test_table_round_trip_carries_dataset_and_version(store):
    store.write_tables("toy", {"tasks": _tasks()})
    table = store.read_table("toy", "tasks")
    assert table.column("name").to_pylist() == ["A", "B"]
    assert store.table_metadata("toy", "tasks")["dataset"] == "toy"


def test_invalid_table_is_refused_and_nothing_written(store):
    bad = pa.table({"task_index": pa.array([0], pa.int64()), "task_key": ["a"], "name": ["A"]})
    with pytest.raises(SchemaError, match=r"\[task_index\]"):
        store.write_tables("toy", {"tasks": bad})
    assert not store.has_table("toy", "tasks")


def test_missing_table_names_the_path(store):
    with pytest.raises(StoreError, match="tasks.parquet"):
        store.read_table("toy", "tasks")


def test_digest_tracks_inputs_params_and_upstream(store):
    record = StageRecord("ingest", inputs={"a.csv": "1"}, params={"split": "pdpp"})
    assert not store.is_current("toy", record)
    store.commit("toy", record)
    assert store.is_current("toy", record)
    assert store.datasets() == ["toy"]
    changed = StageRecord("ingest", inputs={"a.csv": "2"}, params={"split": "pdpp"})
    assert not store.is_current("toy", changed)
    below = StageRecord("windows:kepp_T3", {}, {}, upstream={"ingest": record.digest})
    other = StageRecord("windows:kepp_T3", {}, {}, upstream={"ingest": changed.digest})
    assert below.digest != other.digest


def test_zarr_group_lives_beside_tables(store):
    import numpy as np

    store.write_tables("toy", {"tasks": _tasks()})
    group = store.group("toy")
    group.create_array("offsets", shape=(3,), dtype="int64")[:] = np.arange(3)
    assert store.group("toy", mode="r")["offsets"][:].tolist() == [0, 1, 2]
    assert store.read_table("toy", "tasks").num_rows == 2
