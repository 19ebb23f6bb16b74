"""``clad-data fetch`` against a loopback server: downloads, resume, the lock, errors, --from."""

from __future__ import annotations

import hashlib
import io
import json
import random
import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_fetch_server import Loopback, write_registry

from pipeline.cli import main
from pipeline.fetch import download as download_module
from pipeline.fetch.download import CHUNK, DownloadOptions
from pipeline.fetch.fetcher import FetchConfig, fetch_dataset
from pipeline.fetch.lockfile import ChecksumError

FAST = DownloadOptions(retries=2, backoff=0.0, timeout=5.0, progress=False)


def make_zip(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buffer.getvalue()


# incompressible features, larger than a download chunk, so a cut-off leaves a partial file
FEATURES = random.Random(0).randbytes(3 * CHUNK)
ARCHIVE = make_zip({"toy_release/tasks.txt": b"task one\n", "processed_data/a_v1.npy": FEATURES})
NOTES = b'{"notes": true}\n'


def toy_registry(tmp_path: Path, urls: dict[str, list[str]]) -> Path:
    """One dataset ``toy``: a zip archive and a plain file."""
    artifacts = [
        {"name": "release", "file": "toy.zip", "kind": "zip", "urls": urls.get("toy.zip", [])},
        {"name": "notes", "file": "notes.json", "kind": "file", "urls": urls.get("notes.json", [])},
    ]
    toy = {"raw_marker": "tasks.txt", "features_dir": "processed_data", "artifacts": artifacts}
    return write_registry(tmp_path / "registry.json", {"toy": toy})


@pytest.fixture
def loopback():
    with Loopback() as running:
        yield running


@pytest.fixture
def served(loopback, tmp_path):
    server = loopback
    server.files.update({"toy.zip": ARCHIVE, "notes.json": NOTES})
    urls = {name: [server.url(name)] for name in server.files}
    return server, toy_registry(tmp_path, urls)


def _fetch(tmp_path, registry, **kw) -> object:
    config = FetchConfig("toy", to=tmp_path / "raw", registry=registry, download=FAST, **kw)
    return fetch_dataset(config, say=lambda _: None)


def _cli(*args: str):
    return CliRunner().invoke(main, ["fetch", *args, "--no-progress", "--retries", "1"])


def test_fetch_downloads_verifies_records_and_reruns_offline(tmp_path, served):
    server, registry = served
    result = _fetch(tmp_path, registry)
    root = tmp_path / "raw" / "toy"
    assert (root / "toy_release" / "tasks.txt").read_bytes() == b"task one\n"
    assert (root / "processed_data" / "a_v1.npy").read_bytes() == FEATURES
    assert (root / "notes.json").read_bytes() == NOTES
    lock = json.loads((tmp_path / "raw" / "clad-sources.lock").read_text())["artifacts"]
    assert lock["toy/release"]["sha256"] == hashlib.sha256(ARCHIVE).hexdigest()
    assert lock["toy/release"]["size"] == len(ARCHIVE)
    assert lock["toy/notes"]["url"] == server.url("notes.json")
    assert [a.recorded for a in result.artifacts] == [True, True]
    before = len(server.requests)
    again = _fetch(tmp_path, registry)
    assert again.up_to_date and len(server.requests) == before  # no network at all


def test_a_download_cut_off_half_way_resumes_with_a_range_request(tmp_path, served):
    server, registry = served
    server.cut_once.add("toy.zip")
    _fetch(tmp_path, registry)
    ranges = [r for name, r in server.requests if name == "toy.zip"]
    assert ranges == [None, f"bytes={len(ARCHIVE) // 2}-"]  # every byte received before the cut
    assert (tmp_path / "raw" / "downloads" / "toy.zip").read_bytes() == ARCHIVE
    assert not (tmp_path / "raw" / "downloads" / "toy.zip.part").exists()


def test_a_part_file_left_by_an_earlier_run_is_resumed(tmp_path, served):
    server, registry = served
    part = tmp_path / "raw" / "downloads" / "toy.zip.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(ARCHIVE[:1000])
    _fetch(tmp_path, registry)
    assert server.requests[0] == ("toy.zip", "bytes=1000-")
    assert (tmp_path / "raw" / "downloads" / "toy.zip").read_bytes() == ARCHIVE


def test_a_server_that_ignores_ranges_restarts_the_file(tmp_path, served):
    server, registry = served
    server.ignore_range.add("toy.zip")
    part = tmp_path / "raw" / "downloads" / "toy.zip.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(b"garbage that must not stay at the front")
    _fetch(tmp_path, registry)
    assert (tmp_path / "raw" / "downloads" / "toy.zip").read_bytes() == ARCHIVE


def test_checksum_mismatch_names_the_artifact_and_both_hashes(tmp_path, served):
    server, registry = served
    _fetch(tmp_path, registry)
    lock = tmp_path / "raw" / "clad-sources.lock"
    server.files["toy.zip"] = make_zip({"toy_release/tasks.txt": b"tampered\n"})
    other = tmp_path / "elsewhere"
    result = _cli("toy", "--to", str(other), "--lock", str(lock), "--registry", str(registry))
    assert result.exit_code == 1
    line = result.output.strip().splitlines()[-1]
    old, new = hashlib.sha256(ARCHIVE).hexdigest(), hashlib.sha256(server.files["toy.zip"])
    assert line.startswith("Error: toy/release [sha256]: toy.zip has sha256 " + new.hexdigest())
    assert old in line and str(lock) in line
    assert not (other / "downloads" / "toy.zip").exists()  # untrusted bytes are not kept
    assert not (other / "toy" / "toy_release").exists()


def test_a_zip_slip_archive_is_refused_and_not_recorded(tmp_path, served):
    server, registry = served
    server.files["toy.zip"] = make_zip({"fine.txt": b"ok", "../../evil.txt": b"pwned"})
    result = _cli("toy", "--to", str(tmp_path / "raw"), "--registry", str(registry))
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        "Error: toy/release: member '../../evil.txt' points outside the target (zip-slip)"
    )
    assert not (tmp_path / "evil.txt").exists() and not (tmp_path / "raw" / "evil.txt").exists()
    assert not (tmp_path / "raw" / "toy" / "fine.txt").exists()
    assert not (tmp_path / "raw" / "clad-sources.lock").exists()
    assert not (tmp_path / "raw" / "downloads" / "toy.zip").exists()


def test_404_on_every_url_is_one_line_naming_the_artifact(tmp_path, loopback):
    server = loopback
    registry = toy_registry(tmp_path, {"toy.zip": [server.url("gone.zip")]})
    result = _cli("toy", "--to", str(tmp_path / "raw"), "--registry", str(registry))
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert lines[-1] == (
        f"Error: toy/release: every URL failed: {server.url('gone.zip')} (HTTP 404 Not Found); "
        "try --mirror URL or --from FILE"
    )
    assert server.names() == ["gone.zip"]  # a 404 is not retried


def test_a_timeout_is_retried_then_reported(tmp_path, served):
    server, registry = served
    server.slow["toy.zip"] = 1.0
    result = _cli(
        "toy", "--to", str(tmp_path / "raw"), "--registry", str(registry), "--timeout", "0.2"
    )
    assert result.exit_code == 1
    assert "toy/release: every URL failed" in result.output
    assert "(timed out after 0.2 s, after 2 tries)" in result.output
    assert server.names().count("toy.zip") == 2


def test_a_full_disk_is_refused_before_writing(tmp_path, served, monkeypatch):
    _, registry = served
    usage = download_module.shutil.disk_usage(tmp_path)
    monkeypatch.setattr(download_module.shutil, "disk_usage", lambda _: usage._replace(free=100))
    with pytest.raises(download_module.DownloadError, match=r"toy/release: needs 0\.00 GB more"):
        _fetch(tmp_path, registry)
    assert not (tmp_path / "raw" / "downloads" / "toy.zip").exists()


def test_mirror_is_tried_first(tmp_path, served):
    server, _ = served
    registry = toy_registry(tmp_path, {"toy.zip": ["http://127.0.0.1:9/x"], "notes.json": []})
    result = _fetch(tmp_path, registry, mirrors=(server.base + "/",))
    assert [a.origin for a in result.artifacts] == [server.url("toy.zip"), server.url("notes.json")]


def test_from_uses_archives_on_disk_without_any_network(tmp_path):
    offline = tmp_path / "downloads_elsewhere"
    offline.mkdir()
    (offline / "toy.zip").write_bytes(ARCHIVE)
    (offline / "notes.json").write_bytes(NOTES)
    registry = toy_registry(tmp_path, {"toy.zip": ["http://127.0.0.1:9/toy.zip"]})
    result = _fetch(tmp_path, registry, sources=(offline,))
    assert [a.state for a in result.artifacts] == ["from disk", "from disk"]
    assert (tmp_path / "raw" / "toy" / "toy_release" / "tasks.txt").is_file()
    assert (offline / "toy.zip").read_bytes() == ARCHIVE  # the user's file is left alone
    lock = json.loads((tmp_path / "raw" / "clad-sources.lock").read_text())["artifacts"]
    assert lock["toy/release"]["url"] == "file:toy.zip"
    (offline / "toy.zip").write_bytes(make_zip({"x": b"other"}))
    (tmp_path / "raw" / ".clad-fetch" / "toy.json").unlink()
    with pytest.raises(ChecksumError, match="toy/release"):
        _fetch(tmp_path, registry, sources=(offline / "toy.zip", offline))


def test_an_artifact_without_urls_asks_for_from(tmp_path):
    registry = toy_registry(tmp_path, {})
    result = _cli("toy", "--to", str(tmp_path / "raw"), "--registry", str(registry))
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        "Error: toy/release [--from]: no public URL is known for toy.zip; pass --from PATH "
        "holding it (or --mirror URL)."
    )


def test_a_web_page_instead_of_the_archive_is_named(tmp_path, served):
    server, registry = served
    server.files["toy.zip"] = b"<!DOCTYPE html><html><body>moved</body></html>"
    result = _cli("toy", "--to", str(tmp_path / "raw"), "--registry", str(registry))
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        f"Error: toy/release: every URL failed: {server.url('toy.zip')} (an HTML page, not a "
        "zip archive); try --mirror URL or --from FILE"
    )
    assert not (tmp_path / "raw" / "downloads" / "toy.zip.part").exists()


def test_unknown_dataset_lists_the_known_ones(tmp_path):
    result = _cli("fmb", "--to", str(tmp_path))
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        "Error: fmb [DATASET]: not in the source registry (known: coin, crosstask, niv, s3d, schema)"
    )


def test_packaged_registry_has_every_dataset_with_verified_urls():
    from pipeline.fetch.registry import load_registry

    registry = load_registry()
    assert sorted(registry.datasets) == ["coin", "crosstask", "niv", "s3d", "schema"]
    for sources in registry.datasets.values():
        for artifact in sources.artifacts:
            assert artifact.verified, artifact.key
            assert all(url.startswith("https://") for url in artifact.urls), artifact.key
    assert registry.get("crosstask").horizons == (3, 4, 5, 6)
    assert registry.get("coin").horizons == registry.get("niv").horizons == (3, 4)
    niv = {a.name: a for a in registry.get("niv").artifacts}
    assert niv["annotations.niv_task.json"].sha256  # SCHEMA's copy, pinned (test_peer_sources)
