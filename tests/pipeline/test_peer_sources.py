"""The peers' public files in the source registry: pinned, and fetched like any artifact.

NIV's annotations (``niv_task.json`` and the 148 csvs) and SCHEMA's split lists are files of
SCHEMA's repository at a pinned commit; the registry lists them as ``files`` groups with their
sizes and sha256 (the annotations under ``niv``, the lists under ``schema``, fetched into
``<to>/schema/`` where the readers look). The NIV fixtures are byte-identical to SCHEMA's copies,
so serving them on a loopback server under the registry's own pins checks the pins and the
whole fetch -> ingest path.
"""

from __future__ import annotations

import functools
import hashlib
import json
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.fetch.registry import load_registry, parse_registry
from pipeline.store import Store
from schemas import InputError

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parents[1] / "shared" / "fixtures" / "niv"
PEERS = ROOT / "data" / "peers"
COMMIT = "15e64be0d3fd01ee79d4a9cff976159923364d54"  # WenliangGuo/SCHEMA
REGISTRY = Path(__file__).resolve().parents[2] / "pipeline" / "fetch" / "data"


def test_the_peer_files_are_pinned_to_one_commit():
    registry = load_registry()
    niv = [a for a in registry.get("niv").artifacts if a.name.startswith("annotations.")]
    assert len(niv) == 1 + 148 and all(a.kind == "file" for a in niv)
    assert niv[0].file == "niv_task.json"
    schema = registry.get("schema")
    assert schema.raw_marker is None  # not a dataset: files other datasets' readers use
    assert {a.file for a in schema.artifacts} == {
        "cross_task_data_False.json",
        "cross_task_data_True.json",
        "crosstask_idices.json",
        "coin_train.json",
        "coin_valid.json",
        "niv_train.json",
        "niv_valid.json",
    }
    for artifact in [*niv, *schema.artifacts]:
        (url,) = artifact.urls
        assert f"/WenliangGuo/SCHEMA/{COMMIT}/" in url and url.endswith(artifact.file)
        if artifact.file != "coin_train.json":  # not in the mirror read: the lock records it
            assert artifact.sha256 and artifact.size, artifact.key


@pytest.mark.parametrize(
    ("files", "message"),
    [
        ({"a.json": [1]}, r"\[datasets.x.artifacts\[0\].files.a.json\]: expected \[size, sha256\]"),
        ({"a.json": [1, "F" * 64]}, r"artifacts\[0\].sha256\]: not a lower-case hex sha256"),
        ({"a/b.json": [1, None], "c/b.json": [2, None]}, "two artifacts share a file"),
    ],
)
def test_a_bad_files_group_is_one_line(files, message):
    entry = {"name": "g", "kind": "file", "base_url": "http://h/", "files": files}
    with pytest.raises(InputError, match=message):
        parse_registry({"datasets": {"x": {"artifacts": [entry]}}}, "r.json")


@pytest.fixture
def server(tmp_path):
    """SCHEMA's repository layout (dataset/niv/) from the fixtures, on a loopback server."""
    root = tmp_path / "www" / "dataset" / "niv"
    (root / "csvs").mkdir(parents=True)
    (root / "niv_task.json").write_bytes((FIXTURES / "niv_task.json").read_bytes())
    for path in (FIXTURES / "csvs").iterdir():
        (root / "csvs" / path.name).write_bytes(path.read_bytes())
    for split, name in (("train", "niv_train.json"), ("test", "niv_valid.json")):
        names = (PEERS / f"schema_niv_{split}.txt").read_text().split()
        (root / name).write_text(json.dumps({vid: {} for vid in names}))
    handler = functools.partial(SimpleHTTPRequestHandler, directory=str(tmp_path / "www"))
    handler.log_message = lambda *args: None  # type: ignore[method-assign]
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/", root
    httpd.shutdown()
    httpd.server_close()


def _group(entry: dict, name: str) -> dict:
    (group,) = [a for a in entry["artifacts"] if a.get("name") == name]
    return group


def test_fetch_niv_needs_no_from_and_ingests_both_splits(server, tmp_path):
    base, served = server
    packaged = json.loads((REGISTRY / "remote_sources.json").read_text())["datasets"]
    annotations = _group(packaged["niv"], "annotations")  # keeps the registry's own pins
    annotations["base_url"] = base + "dataset/niv/"
    lists = _group(packaged["schema"], "niv")
    lists["base_url"] = base
    for name in ("niv_train.json", "niv_valid.json"):  # written here: pin what is served
        data = (served / name).read_bytes()
        lists["files"][f"dataset/niv/{name}"] = [len(data), hashlib.sha256(data).hexdigest()]
    datasets = {
        "niv": {**packaged["niv"], "artifacts": [annotations]},
        "schema": {**packaged["schema"], "artifacts": [lists]},
    }
    registry = tmp_path / "registry.json"
    registry.write_text(json.dumps({"datasets": datasets}))
    to = tmp_path / "raw"
    for dataset in ("niv", "schema"):
        args = ["fetch", dataset, "--to", str(to), "--registry", str(registry), "--no-progress"]
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, result.output
    assert (to / "niv" / "niv_task.json").is_file() and (to / "niv" / "coffee_0001.csv").is_file()
    assert (to / "schema" / "niv_train.json").is_file()
    for split, counts in (("schema", "test 45, train 103"), ("pdpp", "test 42, train 100")):
        store = tmp_path / f"{split}.zarr"
        ingest = ["ingest", "niv", "--raw", str(to / "niv"), "--store", str(store)]
        result = CliRunner().invoke(main, [*ingest, "--split", split])
        assert result.exit_code == 0, result.output
        assert counts in result.output
        assert Store(store).read_table("niv", "steps").num_rows > 0
