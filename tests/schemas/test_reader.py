"""schemas.reader, schemas.stages and schemas.groups: the read-only store, on disk and in memory."""

from __future__ import annotations

import json
import os
import uuid

import pyarrow as pa
import pytest
from builders.toy import DATASET

from pipeline.stages.materialise import materialise_windows
from pipeline.store import StageRecord, Store
from schemas import SCHEMA_VERSION, SchemaError, StoreError, layout, stages
from schemas.groups import WindowsAttrs
from schemas.reader import StoreReader, parse_manifest
from schemas.tables import TASKS


@pytest.fixture(params=["disk", "memory"])
def url(request, tmp_path) -> str:
    if request.param == "disk":
        return str(tmp_path / "s.zarr")
    return f"memory://{uuid.uuid4().hex}/s.zarr"


def _written(url: str) -> Store:
    store = Store(url)
    tasks = pa.table({"task_index": [0], "task_key": ["a"], "name": ["A"]}, schema=TASKS)
    store.write_tables("toy", {"tasks": tasks})
    store.commit("toy", StageRecord(stages.INGEST, {}, {}))
    store.group("toy").create_array("offsets", shape=(2,), dtype="int64")[:] = [0, 4]
    return store


def test_the_reader_reads_what_the_store_wrote(url):
    _written(url)
    reader = StoreReader(url)
    assert reader.local == url.startswith("/") and repr(reader) == f"StoreReader({url!r})"
    assert reader.datasets() == ["toy"] and reader.tables("toy") == ["tasks"]
    assert reader.read_table("toy", "tasks").column("name").to_pylist() == ["A"]
    assert reader.table_rows("toy", "tasks") == 1
    assert reader.table_metadata("toy", "tasks")["schema_version"] == SCHEMA_VERSION
    assert reader.stage_digest("toy", stages.INGEST) == StageRecord(stages.INGEST, {}, {}).digest
    assert reader.read_array("toy", layout.OFFSETS)[:].tolist() == [0, 4]
    assert "offsets" in reader.read_group("toy")
    reader.require_dataset("toy")
    assert isinstance(Store(url), StoreReader)  # the writer reads the same way


def test_missing_parts_are_store_errors_naming_them(url):
    reader = StoreReader(url)
    with pytest.raises(StoreError, match="no store here"):
        reader.committed("toy")
    assert reader.manifest("toy") == {} and reader.datasets() == []
    _written(url)
    with pytest.raises(StoreError, match="dataset 'other' is not in this store"):
        reader.committed("other")
    with pytest.raises(StoreError, match=r"toy/text/minilm: no such array"):
        reader.read_array("toy", layout.text_array("minilm"))
    with pytest.raises(StoreError, match=r"toy/offsets: no array group here"):
        reader.read_group("toy", layout.OFFSETS)  # an array, not a group
    with pytest.raises(StoreError, match=r"other: no array group for this dataset"):
        Store(url).group("other", mode="r")
    with pytest.raises(StoreError, match="no table 'actions'"):
        reader.read_table("toy", "actions")
    with pytest.raises(StoreError, match=r"no windows:kepp_T3 stage: run clad-data windows"):
        reader.require_fresh("toy", stages.windows_stage("kepp", 3), "clad-data windows")


def test_a_reader_never_creates_the_store(tmp_path):
    reader = StoreReader(tmp_path / "absent.zarr")
    with pytest.raises(StoreError):
        reader.read_group("toy")
    assert not os.path.exists(tmp_path / "absent.zarr")


def test_a_truncated_manifest_is_one_store_error_for_reader_and_writer(url):
    store = _written(url)
    path = store.path("toy", layout.MANIFEST)
    text = store.fs.cat_file(path)
    store.fs.pipe_file(path, text[: len(text) // 2])
    for reader in (StoreReader(url), store):
        with pytest.raises(StoreError, match=r"manifest.json \[stages\]: unreadable manifest"):
            reader.manifest("toy")
    with pytest.raises(StoreError, match="unreadable manifest"):
        store.commit("toy", StageRecord("features", {}, {}))  # a writer does not overwrite it


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"stages": {"ingest": {"dig', r"m.json \[stages\]: unreadable manifest"),
        (b"\xff\xfe", r"m.json \[stages\]: unreadable manifest"),
        ("[1, 2]", r"m.json \[stages\]: manifest has no 'stages' table"),
        ('{"stages": {"ingest": {}}}', r"m.json \[stages.ingest.digest\]: stage record"),
        ('{"stages": {"a": {"digest": "x", "upstream": 3}}}', r"\[stages.a.upstream\]"),
    ],
)
def test_bad_manifests_are_store_errors(text, message):
    with pytest.raises(StoreError, match=message):
        parse_manifest(text, "m.json")
    good = {"ingest": {"digest": "i1"}, "features": {"digest": "f", "upstream": {"ingest": "i1"}}}
    assert parse_manifest(json.dumps({"stages": good}), "m.json") == good


def test_a_table_breaking_its_contract_is_a_schema_error(tmp_path):
    import pyarrow.parquet as pq

    store = _written(str(tmp_path / "s.zarr"))
    bad = pa.table({"task_index": pa.array([0], pa.int64()), "task_key": ["a"], "name": ["A"]})
    pq.write_table(bad, store.table_path("toy", "tasks"))
    with pytest.raises(SchemaError, match=r"\[task_index\]"):
        StoreReader(store.url).read_table("toy", "tasks")
    assert StoreReader(store.url).read_table("toy", "tasks", validate=False).num_rows == 1


def test_stage_names_are_spelled_in_one_place():
    assert stages.windows_stage("kepp", 3) == "windows:kepp_T3"
    assert stages.materialise_stage("pdpp", 6) == "materialise:pdpp_T6"
    assert stages.text_stage("minilm") == "text:minilm"
    assert stages.split_stage("materialise:kepp_T3") == ("materialise", "kepp_T3")
    assert stages.split_stage(stages.FEATURES) == ("features", None)
    committed = ["ingest", "text:b", "windows:kepp_T3", "text:a", "features"]
    assert stages.subjects(committed, stages.TEXT) == ["a", "b"]


def test_windows_attrs_round_trip_through_the_group(tmp_path, make_toy_store):
    toy = make_toy_store(tmp_path / "s.zarr", tmp_path, per_video=5)
    materialise_windows(toy.store, DATASET, "kepp", 3)
    where = layout.window_group("kepp", 3)
    stored = toy.store.read_group(DATASET, where).attrs
    attrs = WindowsAttrs.from_attrs(stored, where)
    assert attrs.to_attrs() == dict(stored)
    assert (attrs.setting, attrs.horizon, attrs.text_encoder, attrs.text_dim) == (
        "kepp",
        3,
        "import",
        6,
    )
    assert attrs.digest == toy.store.stage_digest(DATASET, stages.materialise_stage("kepp", 3))
    assert WindowsAttrs.from_attrs(attrs.to_attrs(), where) == attrs


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"schema_version": "0.1"}, r"\[schema_version\]: schema version 0.1, expected"),
        ({"n_windows": None}, r"\[n_windows\]: attribute is NoneType: expected int"),
        ({"horizon": True}, r"\[horizon\]: attribute is bool"),
        ({"text_encoder": 3}, r"\[text_encoder\]: attribute is int: expected str \| None"),
    ],
)
def test_windows_attrs_name_the_attribute_that_is_wrong(change, message):
    good = WindowsAttrs("toy", "kepp", 3, 3, 10, 24, None, None, SCHEMA_VERSION, "d").to_attrs()
    with pytest.raises(StoreError, match=r"^g " + message):
        WindowsAttrs.from_attrs({**good, **change}, "g")
    missing = {k: v for k, v in good.items() if k != "digest"}
    with pytest.raises(StoreError, match=r"\[digest\]: missing attribute: rerun clad-data windows"):
        WindowsAttrs.from_attrs(missing, "g")
    assert WindowsAttrs.from_attrs(good, "g").text_dim is None


def test_an_unknown_dataset_lists_the_datasets_present(tmp_path, build_store):
    from builders.toy import DATASET

    from schemas.reader import StoreReader

    store = build_store(tmp_path, (3,))
    with pytest.raises(
        StoreError, match=rf"dataset 'sim' is not in this store \(present: {DATASET}\)"
    ):
        StoreReader(str(store)).committed("sim")
