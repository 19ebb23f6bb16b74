"""``clad-data fetch`` against servers that lie: every case is one line, and nothing is kept
that the lock would later trust (no placed file, no lock entry, no download; a ``.part`` only
where a re-run should resume it)."""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import random
import tarfile
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_fetch import make_zip
from test_fetch_server import Loopback

from pipeline.cli import main
from pipeline.fetch.download import DownloadError, DownloadOptions
from pipeline.fetch.fetcher import FetchConfig, fetch_dataset
from security.servers import (
    Hostile,
    Reply,
    bytes_under,
    one_artifact,
    refusal,
    write_lock,
)


def make_tar(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tf:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


PAGE = b"<!DOCTYPE html>\n<html><head><title>Sign in</title></head><body>moved</body></html>"
ZIP = make_zip({"toy_release/tasks.txt": b"task one\n"})
TAR = make_tar({"toy_release/tasks.txt": b"task one\n"})
NPY = b"\x93NUMPY\x01\x00" + bytes(120)
JSON = b'{"notes": true}\n'
ARTIFACTS = {  # kind, file name, good bytes
    "zip": ("zip", "toy.zip", ZIP),
    "tar": ("tar", "toy.tar.gz", TAR),
    "json": ("file", "notes.json", JSON),
    "npy": ("file", "dict.npy", NPY),
}


@pytest.fixture
def hostile():
    with Hostile() as server:
        yield server


def fetch_cli(tmp_path: Path, registry: Path, *extra: str):
    args = ["fetch", "toy", "--to", str(tmp_path / "raw"), "--registry", str(registry)]
    return CliRunner().invoke(main, [*args, "--no-progress", "--retries", "0", *extra])


def nothing_kept(tmp_path: Path) -> None:
    """No placed file, no lock, no download, no part: nothing a re-run would trust."""
    raw = tmp_path / "raw"
    assert not (raw / "toy").exists() or not any((raw / "toy").iterdir())
    assert not (raw / "clad-sources.lock").exists()
    assert not (raw / "downloads").exists() or not any((raw / "downloads").iterdir())
    assert not (raw / ".clad-fetch" / "toy.json").exists()


def serve(tmp_path, hostile, name: str, reply: Reply) -> Path:
    kind, file, _ = ARTIFACTS[name]
    hostile.replies[file] = reply
    return one_artifact(tmp_path, kind, file, hostile.url(file))


@pytest.mark.parametrize("name", sorted(ARTIFACTS))
@pytest.mark.parametrize("ctype", ["text/html; charset=utf-8", "application/octet-stream", ""])
def test_a_web_page_is_refused_for_every_kind(tmp_path, hostile, name, ctype):
    headers = {"Content-Type": ctype} if ctype else {}
    registry = serve(tmp_path, hostile, name, Reply(PAGE, headers))
    line = refusal(fetch_cli(tmp_path, registry))
    assert "every URL failed" in line and "an HTML page" in line, line
    nothing_kept(tmp_path)


@pytest.mark.parametrize(
    ("name", "ctype"),
    [
        ("zip", "application/x-tar"),
        ("zip", "text/plain"),
        ("tar", "application/zip"),
        ("npy", "text/plain"),
        ("json", "application/zip"),
    ],
)
def test_a_content_type_naming_another_format_is_refused(tmp_path, hostile, name, ctype):
    _, _, good = ARTIFACTS[name]
    registry = serve(tmp_path, hostile, name, Reply(good, {"Content-Type": ctype}))
    line = refusal(fetch_cli(tmp_path, registry))
    assert f"(Content-Type {ctype} is not " in line, line
    nothing_kept(tmp_path)


@pytest.mark.parametrize(
    ("name", "body", "problem"),
    [
        ("zip", TAR, "not a zip archive"),
        ("tar", ZIP, "not a tar archive"),
        ("npy", JSON, "not a .npy array"),
        ("json", NPY, "not JSON"),
    ],
)
def test_bytes_of_another_format_are_refused_by_their_magic(tmp_path, hostile, name, body, problem):
    registry = serve(tmp_path, hostile, name, Reply(body, {"Content-Type": "binary/octet-stream"}))
    line = refusal(fetch_cli(tmp_path, registry))
    assert problem in line, line
    nothing_kept(tmp_path)


def test_identity_is_asked_and_a_gzip_bomb_is_refused_undecoded(tmp_path, hostile):
    bomb = gzip.compress(bytes(100 << 20), compresslevel=9)  # 100 MB of zeros in ~100 kB
    assert len(bomb) < 200_000
    headers = {"Content-Encoding": "gzip", "Content-Type": "application/zip"}
    registry = serve(tmp_path, hostile, "zip", Reply(bomb, headers))
    line = refusal(fetch_cli(tmp_path, registry))
    assert "(Content-Encoding gzip although identity was asked" in line, line
    assert hostile.requests[0][1]["Accept-Encoding"] == "identity"
    nothing_kept(tmp_path)
    assert bytes_under(tmp_path) < 10_000  # the registry: no decoded byte was written


def test_a_gzip_encoded_tar_gz_is_kept_as_sent(tmp_path, hostile):
    """Apache's AddEncoding on .tar.gz: the encoded bytes are the file, and it completes."""
    headers = {"Content-Encoding": "gzip", "Content-Type": "application/x-tar"}
    registry = serve(tmp_path, hostile, "tar", Reply(TAR, headers))
    result = fetch_cli(tmp_path, registry)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "raw" / "downloads" / "toy.tar.gz").read_bytes() == TAR
    assert (tmp_path / "raw" / "toy" / "toy_release" / "tasks.txt").read_bytes() == b"task one\n"


def test_gzip_on_the_wire_for_a_plain_file_is_refused(tmp_path, hostile):
    headers = {"Content-Encoding": "gzip"}
    registry = serve(tmp_path, hostile, "json", Reply(gzip.compress(JSON), headers))
    line = refusal(fetch_cli(tmp_path, registry))
    assert "Content-Encoding gzip although identity was asked" in line
    nothing_kept(tmp_path)


def test_an_endless_body_stops_at_the_size_the_lock_records(tmp_path, hostile):
    registry = serve(tmp_path, hostile, "json", Reply(b"{" + b" " * 4095, endless=True))
    write_lock(tmp_path / "raw" / "clad-sources.lock", "toy/part", "notes.json", b"x" * 60)
    lock_before = (tmp_path / "raw" / "clad-sources.lock").read_bytes()
    line = refusal(fetch_cli(tmp_path, registry))
    assert "(sent more than the 60 bytes the lock records; stopped there)" in line, line
    assert (tmp_path / "raw" / "clad-sources.lock").read_bytes() == lock_before
    assert not (tmp_path / "raw" / "toy").exists()
    assert bytes_under(tmp_path / "raw" / "downloads") == 0


def test_an_endless_body_stops_at_the_registry_size_or_the_maximum(tmp_path, hostile):
    hostile.replies["notes.json"] = Reply(b"[" + b"0," * 4095, endless=True)
    registry = one_artifact(tmp_path, "file", "notes.json", hostile.url("notes.json"), size=100)
    line = refusal(fetch_cli(tmp_path, registry))
    assert "(sent more than the 100 bytes the registry records; stopped there)" in line, line
    registry = one_artifact(tmp_path, "file", "notes.json", hostile.url("notes.json"))
    line = refusal(fetch_cli(tmp_path, registry, "--max-download-gb", "0.001"))
    assert f"sent more than the {int(0.001 * 2**30)} bytes --max-download-gb allows" in line
    nothing_kept(tmp_path)


def test_an_announced_length_over_the_cap_is_refused_before_a_byte(tmp_path, hostile):
    registry = serve(tmp_path, hostile, "zip", Reply(ZIP + bytes(10_000)))
    write_lock(tmp_path / "raw" / "clad-sources.lock", "toy/part", "toy.zip", ZIP)
    line = refusal(fetch_cli(tmp_path, registry))
    assert f"(announces {len(ZIP) + 10_000} bytes, more than the {len(ZIP)} bytes the lock" in line
    assert bytes_under(tmp_path / "raw" / "downloads") == 0


def test_a_drip_stops_at_the_deadline_and_the_part_resumes(tmp_path, hostile):
    features = random.Random(1).randbytes(4000)
    archive = make_zip({"toy_release/tasks.txt": b"t\n", "processed_data/a.npy": features})
    registry = serve(tmp_path, hostile, "zip", Reply(archive, drip=0.01))
    line = refusal(fetch_cli(tmp_path, registry, "--deadline", "0.6"))
    assert line == (
        "Error: toy/part: not done within the deadline of 0.6 s (--deadline); "
        f"toy.zip.part ({(tmp_path / 'raw/downloads/toy.zip.part').stat().st_size} bytes) "
        "is kept: re-run to resume"
    )
    held = (tmp_path / "raw" / "downloads" / "toy.zip.part").read_bytes()
    assert 0 < len(held) < len(archive) and archive.startswith(held)
    assert not (tmp_path / "raw" / "clad-sources.lock").exists()
    with Loopback() as good:
        good.files["toy.zip"] = archive
        result = fetch_cli(tmp_path, registry, "--mirror", good.url(""))
    assert result.exit_code == 0, result.output
    assert good.requests == [("toy.zip", f"bytes={len(held)}-")]
    assert (tmp_path / "raw" / "toy" / "processed_data" / "a.npy").read_bytes() == features
    lock = json.loads((tmp_path / "raw" / "clad-sources.lock").read_text())["artifacts"]
    assert lock["toy/part"]["sha256"] == hashlib.sha256(archive).hexdigest()


def test_a_drip_below_the_minimum_rate_is_given_up_and_kept(tmp_path, hostile):
    registry = serve(tmp_path, hostile, "zip", Reply(ZIP, drip=0.02))
    pace = DownloadOptions(retries=1, backoff=0.0, min_rate=200.0, rate_window=0.3, progress=False)
    config = FetchConfig("toy", to=tmp_path / "raw", registry=registry, download=pace)
    with pytest.raises(DownloadError) as refused:
        fetch_dataset(config, say=lambda _: None)
    message = str(refused.value)
    assert (
        "\n" not in message
        and "(slower than 200 B/s over 0.3 s (--min-rate), after 2 tries)" in message
    )
    part = tmp_path / "raw" / "downloads" / "toy.zip.part"
    assert part.stat().st_size > 0 and ZIP.startswith(part.read_bytes())
