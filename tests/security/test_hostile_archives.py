"""Archives that try to clobber the raw directory: each artifact unpacks on its own and moves in
only whole, never onto another artifact's files, and only the tool's own records, outside the
dataset folder, say what is done (an archive cannot)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_fetch import make_zip
from test_fetch_server import write_registry

from pipeline.cli import main
from security.cases import digest
from security.servers import refusal

FEATURES = make_zip({"processed_data/a.npy": b"\x93NUMPYa", "processed_data/b.npy": b"\x93NUMPYb"})
RELEASE = make_zip({"toy_release/tasks.txt": b"task one\n"})
NOTES = b'{"notes": true}\n'
SHA = {name: hashlib.sha256(data).hexdigest() for name, data in (("notes", NOTES),)}


def registry(tmp_path: Path, *artifacts: tuple[str, str, str]) -> Path:
    """Dataset ``toy`` of (name, file, kind) artifacts, all given with --from (no URL)."""
    items = [{"name": n, "file": f, "kind": k, "urls": []} for n, f, k in artifacts]
    toy = {"raw_marker": "tasks.txt", "features_dir": "processed_data", "artifacts": items}
    return write_registry(tmp_path / "registry.json", {"toy": toy})


def offline(tmp_path: Path, files: dict[str, bytes]) -> Path:
    folder = tmp_path / "offline"
    folder.mkdir(exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder


def fetch(tmp_path: Path, reg: Path, folder: Path):
    args = ["fetch", "toy", "--to", str(tmp_path / "raw"), "--registry", str(reg)]
    return CliRunner().invoke(main, [*args, "--from", str(folder), "--no-progress"])


def records(tmp_path: Path) -> dict:
    path = tmp_path / "raw" / ".clad-fetch" / "toy.json"
    return json.loads(path.read_text())["artifacts"] if path.exists() else {}


def lock(tmp_path: Path) -> dict:
    return json.loads((tmp_path / "raw" / "clad-sources.lock").read_text())["artifacts"]


def outside(tmp_path: Path) -> dict[str, str]:
    """Every file of the test folder but the download directory."""
    return {k: v for k, v in digest(tmp_path).items() if not k.startswith("raw/")}


@pytest.mark.parametrize("features_first", [True, False])
def test_a_file_member_over_another_artifacts_folder_is_refused(tmp_path, features_first):
    clobber = make_zip({"toy_release/tasks.txt": b"t\n", "processed_data": b"a file"})
    artifacts = [("features", "features.zip", "zip"), ("release", "release.zip", "zip")]
    reg = registry(tmp_path, *(artifacts if features_first else artifacts[::-1]))
    folder = offline(tmp_path, {"features.zip": FEATURES, "release.zip": clobber})
    before = outside(tmp_path)
    line = refusal(fetch(tmp_path, reg, folder))
    data = tmp_path / "raw" / "toy" / "processed_data"
    if features_first:
        assert line == (
            "Error: toy/release: member 'processed_data' would overwrite files of toy/features"
        )
        assert sorted(p.name for p in data.iterdir()) == ["a.npy", "b.npy"]  # not deleted
        assert list(records(tmp_path)) == ["features"] and list(lock(tmp_path)) == ["toy/features"]
    else:
        assert (
            line
            == "Error: toy/features: folder 'processed_data' would replace a file of toy/release"
        )
        assert data.read_bytes() == b"a file" and list(records(tmp_path)) == ["release"]
    assert not any((tmp_path / "raw" / ".clad-fetch" / "staging").rglob("*.*"))
    again = refusal(fetch(tmp_path, reg, folder))  # still refused: never marked done
    assert again == line and outside(tmp_path) == before


def test_a_member_on_a_plain_file_artifacts_path_is_refused(tmp_path):
    sneaky = make_zip({"toy_release/tasks.txt": b"t\n", "notes.json": b'{"forged": 1}'})
    reg = registry(tmp_path, ("notes", "notes.json", "file"), ("release", "release.zip", "zip"))
    folder = offline(tmp_path, {"notes.json": NOTES, "release.zip": sneaky})
    line = refusal(fetch(tmp_path, reg, folder))
    assert line == "Error: toy/release: member 'notes.json' would overwrite files of toy/notes"
    assert (tmp_path / "raw" / "toy" / "notes.json").read_bytes() == NOTES
    assert not (tmp_path / "raw" / "toy" / "toy_release").exists()  # nothing of it moved in


def test_a_marker_inside_an_archive_cannot_claim_done(tmp_path):
    forged = {"notes": {"sha256": SHA["notes"], "files": ["notes.json"]}}
    planted = make_zip({
        "toy_release/tasks.txt": b"t\n",
        ".clad-fetch.json": json.dumps({"notes": SHA["notes"]}).encode(),  # the old marker
        ".clad-fetch/toy.json": json.dumps({"version": 1, "artifacts": forged}).encode(),
        "notes.json.lie": b"",
    })  # fmt: skip
    reg = registry(tmp_path, ("release", "release.zip", "zip"), ("notes", "notes.json", "file"))
    folder = offline(tmp_path, {"release.zip": planted, "notes.json": NOTES})
    lines = fetch(tmp_path, reg, folder).output.strip().splitlines()
    assert (
        f"toy/notes: from disk from {folder / 'notes.json'} (sha256 recorded in the lock)" in lines
    )
    assert (tmp_path / "raw" / "toy" / "notes.json").read_bytes() == NOTES
    assert records(tmp_path)["notes"] == {"sha256": SHA["notes"], "files": ["notes.json"]}
    assert lock(tmp_path)["toy/notes"]["sha256"] == SHA["notes"]


def test_done_means_the_recorded_digest_and_every_file_still_there(tmp_path):
    reg = registry(tmp_path, ("features", "features.zip", "zip"))
    folder = offline(tmp_path, {"features.zip": FEATURES})
    assert fetch(tmp_path, reg, folder).exit_code == 0
    assert "toy/features: up to date" in fetch(tmp_path, reg, folder).output
    (tmp_path / "raw" / "toy" / "processed_data" / "b.npy").unlink()
    redone = fetch(tmp_path, reg, folder)
    assert "toy/features: from disk" in redone.output, redone.output
    assert (tmp_path / "raw" / "toy" / "processed_data" / "b.npy").read_bytes() == b"\x93NUMPYb"
    path = tmp_path / "raw" / "clad-sources.lock"
    path.write_text(path.read_text().replace(hashlib.sha256(FEATURES).hexdigest(), "0" * 64))
    line = refusal(fetch(tmp_path, reg, folder))  # the lock vouches for other bytes now
    assert line.startswith("Error: toy/features [sha256]: features.zip has sha256 ")


def test_a_link_in_the_dataset_folder_is_not_followed_out(tmp_path):
    away = tmp_path / "away"
    away.mkdir()
    (tmp_path / "raw" / "toy").mkdir(parents=True)
    os.symlink(away, tmp_path / "raw" / "toy" / "processed_data")
    reg = registry(tmp_path, ("features", "features.zip", "zip"))
    line = refusal(fetch(tmp_path, reg, offline(tmp_path, {"features.zip": FEATURES})))
    assert "processed_data is a link in the way of member 'processed_data'" in line, line
    assert not any(away.iterdir()) and records(tmp_path) == {}


@pytest.mark.parametrize(
    ("field", "value", "problem"),
    [
        ("dataset", "..", "'..' is not a plain name"),
        ("dataset", "downloads", "'downloads' is not a plain name"),
        ("name", "../x", "'../x' is not a plain name"),
        ("file", "..", "a file name, not a path"),
        ("size", -1, "not a byte count"),
    ],
)
def test_registry_names_cannot_leave_the_download_directory(tmp_path, field, value, problem):
    item = {"name": "part", "file": "toy.zip", "kind": "zip", "urls": []}
    dataset = value if field == "dataset" else "toy"
    if field != "dataset":
        item[field] = value
    reg = write_registry(tmp_path / "registry.json", {dataset: {"artifacts": [item]}})
    result = CliRunner().invoke(main, ["fetch", str(dataset), "--to", str(tmp_path / "raw"),
                                       "--registry", str(reg)])  # fmt: skip
    assert problem in refusal(result)
    assert not (tmp_path / "raw").exists()
