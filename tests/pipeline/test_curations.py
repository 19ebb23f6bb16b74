"""Several curations of one dataset side by side in one store (``ingest --name``).

PDPP's CrossTask (its split, 105 merged actions) as ``crosstask`` and SCHEMA's (PlaTe's split,
the 133 task-steps in its order) as ``crosstask-schema``: every later stage takes the store name
as ``--dataset``, so one store serves both protocols. An ingest without ``--name`` records what
it recorded before the option existed, so a store built then is still up to date.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.store import Store

ROOT = Path(__file__).resolve().parents[1]
PEERS = ROOT / "data" / "peers"
RELEASE = ROOT.parents[1] / "shared" / "fixtures" / "crosstask" / "crosstask_release"
pytestmark = pytest.mark.skipif(not RELEASE.is_dir(), reason="needs ../shared/fixtures")


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    """The release with SCHEMA's files where ``clad-data fetch schema`` puts them."""
    root = tmp_path_factory.mktemp("raw")
    (root / "crosstask").mkdir()
    (root / "crosstask" / "crosstask_release").symlink_to(RELEASE, target_is_directory=True)
    (root / "schema").mkdir()
    for split, name in (("train", "False"), ("test", "True")):
        stems = (PEERS / f"plate_{split}.txt").read_text().split()
        entries = [{"id": dict(zip(("task", "vid"), s.split("_", 1), strict=True))} for s in stems]
        (root / "schema" / f"cross_task_data_{name}.json").write_text(json.dumps(entries))
    indices = (PEERS / "crosstask_idices.json").read_bytes()
    (root / "schema" / "crosstask_idices.json").write_bytes(indices)
    return root / "crosstask" / "crosstask_release"


def _run(*args: str):
    return CliRunner().invoke(main, list(args))


def test_two_curations_of_crosstask_in_one_store(raw, tmp_path):
    url = str(tmp_path / "s.zarr")
    pdpp = _run("ingest", "crosstask", "--raw", str(raw), "--store", url)
    assert pdpp.exit_code == 0, pdpp.output
    schema = _run(
        "ingest", "crosstask", "--raw", str(raw), "--store", url,
        "--split", "plate", "--vocabulary", "schema", "--name", "crosstask-schema",
    )  # fmt: skip
    assert schema.exit_code == 0, schema.output
    assert schema.output.startswith("crosstask-schema: ingested 18 tasks, 133 actions")
    store = Store(url)
    assert store.datasets() == ["crosstask", "crosstask-schema"]
    assert store.read_table("crosstask", "actions").num_rows == 105
    assert store.read_table("crosstask-schema", "actions").num_rows == 133
    frames = tmp_path / "frames.json"
    videos = store.read_table("crosstask", "videos")["video_id"].to_pylist()
    frames.write_text(json.dumps(dict.fromkeys(videos, 10_000)))
    for dataset, setting in (("crosstask", "pdpp"), ("crosstask-schema", "schema")):
        args = ["windows", "--dataset", dataset, "--setting", setting, "--T", "3"]
        result = _run(*args, "--frames", str(frames), "--store", url)
        assert result.exit_code == 0, result.output
    schema_windows = store.read_table("crosstask-schema", "windows_schema_T3")
    splits = schema_windows["split"].to_pylist()
    assert (splits.count("train"), splits.count("test")) == (12293, 2030)
    assert not store.has_table("crosstask", "windows_schema_T3")
    assert store.manifest("crosstask-schema")["ingest"]["params"]["name"] == "crosstask-schema"
    assert store.provenance("crosstask-schema") == {
        "simulated": False, "generator": None, "release": "crosstask_release",
        "curation": {"split": "plate", "vocabulary": "schema", "name": "crosstask-schema"},
    }  # fmt: skip


def test_the_store_says_when_the_simulator_made_a_dataset(tmp_path):
    from pipeline.simulate.crosstask import SimulateConfig, simulate

    sim = simulate(SimulateConfig(out=tmp_path / "sim", tasks=2, videos_per_task=4, dim=8))
    url = str(tmp_path / "s.zarr")
    assert _run("ingest", "crosstask", "--raw", str(sim.release_dir), "--store", url,
                "--split", str(sim.out / "split.txt")).exit_code == 0  # fmt: skip
    found = Store(url).provenance("crosstask")
    assert found["simulated"] and found["generator"] == "pipeline.simulate.crosstask"
    info = _run("info", "--store", url)
    assert "provenance: simulated (pipeline.simulate.crosstask)" in info.output


def test_an_unnamed_ingest_records_what_it_did_before(raw, tmp_path):
    url = str(tmp_path / "s.zarr")
    assert _run("ingest", "crosstask", "--raw", str(raw), "--store", url).exit_code == 0
    params = Store(url).manifest("crosstask")["ingest"]["params"]
    assert "name" not in params  # the digest of an ingest before --name existed


def test_a_name_that_is_not_one_path_part_is_a_usage_error(raw, tmp_path):
    url = tmp_path / "s.zarr"
    result = _run("ingest", "crosstask", "--raw", str(raw), "--store", str(url), "--name", "a/b")
    assert result.exit_code == 2 and "name 'a/b': letters, digits" in result.output
    assert not url.exists()
