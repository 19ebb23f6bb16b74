"""Every stage command on a simulated release: fsspec URLs, unknown datasets, crash then re-run.

The release is ``clad-data simulate``'s (2 tasks, 3 videos each, 16-d), so each command runs on
real files through its real writers.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.simulate.crosstask import SimulateConfig, simulate
from pipeline.store import Store
from pipeline.validate import validate_store
from schemas import StoreError


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("stages") / "sim"
    simulate(SimulateConfig(out=out, tasks=2, videos_per_task=3, dim=16))
    return out


def stage_args(sim: Path) -> dict[str, list[str]]:
    return {
        "ingest": ["ingest", "crosstask", "--raw", str(sim / "crosstask_release"),
                   "--split", str(sim / "split.txt")],
        "features": ["features", "import", "--dataset", "crosstask",
                     "--from", str(sim / "processed_data"), "--scheduler", "threads"],
        "text": ["text", "--dataset", "crosstask", "--encoder", "import", "--name", "sim",
                 "--embeddings", str(sim / "act_lang_emb.npz")],
        "windows": ["windows", "--dataset", "crosstask", "--setting", "pdpp", "--T", "3"],
    }  # fmt: skip


def run(args: list[str], store_url: str):
    return CliRunner().invoke(main, [*args, "--store", store_url])


def build(sim: Path, store_url: str, stages=("ingest", "features", "text", "windows")) -> None:
    for stage in stages:
        result = run(stage_args(sim)[stage], store_url)
        assert result.exit_code == 0, (stage, result.output)


def test_file_url_through_every_stage_validate_and_info(sim, tmp_path):
    url = (tmp_path / "s.zarr").as_uri()
    build(sim, url)
    assert run(["validate"], url).output.strip().endswith("ok (crosstask)")
    info = run(["info"], url).output
    assert f"store {url}: 1 dataset(s)" in info and "windows/pdpp_T3/obs" in info
    assert "transitions" in info  # the windows command builds the planners' graph too
    again = run(stage_args(sim)["ingest"], url)
    assert again.exit_code == 0 and again.output.startswith("crosstask: up to date")


@pytest.mark.parametrize("command", ["ingest", "features", "text", "windows", "validate", "info"])
def test_the_cli_refuses_a_memory_store_in_one_line(sim, command):
    args = stage_args(sim).get(command, [command])
    result = run(args, f"memory://{uuid.uuid4().hex}/s.zarr")
    assert result.exit_code == 1 and "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "[--store]: an in-memory store lives only as long as" in lines[0]


def test_a_memory_store_works_through_the_python_api(sim):
    from pipeline.encoders.text import TextConfig
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.features_import import ImportConfig, import_features
    from pipeline.stages.ingest import run_ingest
    from pipeline.stages.text import embed_actions
    from pipeline.stages.windows import WindowsConfig, run_windows

    store = Store(f"memory://{uuid.uuid4().hex}/s.zarr")
    raw, split = sim / "crosstask_release", str(sim / "split.txt")
    run_ingest(store, IngestConfig(dataset="crosstask", raw=raw, split=split))
    import_features(store, ImportConfig("crosstask", sim / "processed_data"))
    embeddings = sim / "act_lang_emb.npz"
    embed_actions(
        store, TextConfig(dataset="crosstask", encoder="import", name="sim", embeddings=embeddings)
    )
    [(windows, arrays)] = run_windows(store, [WindowsConfig("crosstask", "pdpp", 3)])
    assert windows.n_windows > 0 and arrays.n_windows == windows.n_windows
    assert validate_store(store) == []


@pytest.mark.parametrize("stage", ["features", "text", "windows", "validate"])
def test_an_unknown_dataset_is_one_line_naming_it(sim, tmp_path, stage):
    url = (tmp_path / "s.zarr").as_uri()
    build(sim, url, stages=("ingest",))
    args = stage_args(sim).get(stage, ["validate", "--dataset", "crosstask"])
    args = [a if a != "crosstask" else "nosuch" for a in args]
    result = run(args, url)
    assert result.exit_code == 1 and "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) <= 2 and "nosuch" in lines[0], lines  # validate adds its count line


def _crash_before_commit(monkeypatch, stage_prefix: str) -> None:
    """Ctrl-C after a stage has written everything but before its manifest entry."""
    real_commit = Store.commit

    def commit(self, dataset, record):
        if record.stage.startswith(stage_prefix):
            raise KeyboardInterrupt
        real_commit(self, dataset, record)

    monkeypatch.setattr(Store, "commit", commit)


@pytest.mark.parametrize(
    ("command", "stage", "uncommitted"),
    [
        ("text", "text:sim", "text/sim: present but not committed"),
        ("windows", "windows:pdpp_T3", "windows_pdpp_T3.parquet: present but not committed"),
        ("windows", "materialise:pdpp_T3", "windows/pdpp_T3: present but not committed"),
    ],
)
def test_a_crash_before_commit_reads_as_not_done_and_a_rerun_equals_a_clean_run(
    sim, tmp_path, monkeypatch, command, stage, uncommitted
):
    from clad.data.windows import WindowStore

    clean_url, url = str(tmp_path / "clean.zarr"), str(tmp_path / "s.zarr")
    build(sim, clean_url)
    build(
        sim,
        url,
        stages=("ingest", "features", "text") if command == "windows" else ("ingest", "features"),
    )
    _crash_before_commit(monkeypatch, stage)
    assert "Aborted" in run(stage_args(sim)[command], url).output
    monkeypatch.undo()
    store = Store(url)
    assert stage not in store.manifest("crosstask")
    assert any(uncommitted in str(p) for p in validate_store(store)), validate_store(store)
    with pytest.raises(StoreError):  # readers never take uncommitted arrays
        WindowStore.open(url, "crosstask", "pdpp", 3)

    build(sim, url, stages=("text", "windows") if command == "text" else ("windows",))
    assert validate_store(store) == []
    clean = Store(clean_url)
    for name in ("text/sim", "windows/pdpp_T3/obs", "windows/pdpp_T3/text"):
        np.testing.assert_array_equal(
            store.group("crosstask", mode="r")[name][:], clean.group("crosstask", mode="r")[name][:]
        )
    table = "windows_pdpp_T3"
    assert store.read_table("crosstask", table).equals(clean.read_table("crosstask", table))
    assert store.stage_digest("crosstask", stage) == clean.stage_digest("crosstask", stage)


def test_an_unknown_text_encoder_fails_before_any_window_is_written(sim, tmp_path):
    url = str(tmp_path / "s.zarr")
    build(sim, url, stages=("ingest", "features", "text"))
    result = run([*stage_args(sim)["windows"], "--text-encoder", "nope"], url)
    assert result.exit_code == 1
    assert result.output.strip().endswith("[text]: no text:nope stage (present: sim)")
    assert not Store(url).has_table("crosstask", "windows_pdpp_T3")


def snapshot(root: Path) -> dict[str, str]:
    """sha256 of every file under the store."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def one_line_failure(result) -> str:
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_windows_after_a_changed_reingest_says_features_are_stale_and_touches_nothing(
    sim, tmp_path
):
    url = str(tmp_path / "s.zarr")
    build(sim, url)
    reingest = [*stage_args(sim)["ingest"][:4], "--split", "random:0.6:3"]
    assert run(reingest, url).exit_code == 0
    before = snapshot(tmp_path / "s.zarr")
    line = one_line_failure(run(stage_args(sim)["windows"], url))
    assert "[features]: features is stale: its ingest stage has changed since" in line
    assert "re-run clad-data features import" in line
    assert snapshot(tmp_path / "s.zarr") == before


def test_no_train_windows_fails_before_any_window_is_written(sim, tmp_path):
    all_test = tmp_path / "all_test.txt"
    lines = (sim / "split.txt").read_text().splitlines()
    all_test.write_text("\n".join(line.replace(",train", ",test") for line in lines) + "\n")
    url = str(tmp_path / "s.zarr")
    ingest = [*stage_args(sim)["ingest"][:4], "--split", str(all_test)]
    assert run(ingest, url).exit_code == 0
    build(sim, url, stages=("features", "text"))
    before = snapshot(tmp_path / "s.zarr")
    line = one_line_failure(run(stage_args(sim)["windows"], url))
    assert line.endswith(
        "windows_pdpp_T3.parquet [split]: no train windows to fit the min-max scaling on"
    )
    assert snapshot(tmp_path / "s.zarr") == before


def test_a_truncated_steps_table_is_one_line_in_validate_and_windows(sim, tmp_path):
    url = str(tmp_path / "s.zarr")
    build(sim, url, stages=("ingest", "features"))
    steps = tmp_path / "s.zarr/crosstask/tables/steps.parquet"
    steps.write_bytes(steps.read_bytes()[: steps.stat().st_size // 2])
    line = one_line_failure(run(stage_args(sim)["windows"], url))
    assert "steps.parquet: unreadable Parquet file" in line
    checked = run(["validate"], url)
    assert checked.exit_code == 1 and "Traceback" not in checked.output
    assert "steps.parquet: unreadable Parquet file" in checked.output


def test_a_store_path_that_is_a_file_is_one_line(sim, tmp_path):
    path = tmp_path / "s.zarr"
    path.write_text("a file")
    line = one_line_failure(run(stage_args(sim)["ingest"], str(path)))
    assert line.endswith("s.zarr [--store]: is a file, not a store directory")
    assert path.read_text() == "a file"


@pytest.mark.parametrize("command", ["ingest", "features", "windows"])
def test_a_read_only_store_is_one_line_and_untouched(sim, tmp_path, monkeypatch, command):
    """``os.access`` says read-only (as on a read-only mount; root ignores chmod)."""
    root = tmp_path / "s.zarr"
    root.mkdir()
    build(sim, str(root), stages=() if command == "ingest" else ("ingest", "features", "text"))
    if command == "features":  # a changed import, so the stage has work to do
        run([*stage_args(sim)["features"], "--chunk-frames", "4", "--shard-frames", "8"], str(root))
    before = snapshot(root)
    real_access = os.access

    def access(path, mode, **kwargs):
        inside = Path(path).resolve().is_relative_to(root.resolve())
        return not (inside and mode & os.W_OK) and real_access(path, mode, **kwargs)

    monkeypatch.setattr(os, "access", access)
    line = one_line_failure(run(stage_args(sim)[command], str(root)))
    assert "[--store]: not writable (a read-only store?)" in line
    assert snapshot(root) == before


def test_an_os_error_while_writing_is_one_line(sim, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / "s.zarr/x.parquet"))

    monkeypatch.setattr(pq, "write_table", denied)
    line = one_line_failure(run(stage_args(sim)["ingest"], str(tmp_path / "s.zarr")))
    assert line.endswith("x.parquet: not writable (Permission denied)")


def test_a_second_writer_refuses_in_one_line_and_wait_is_accepted(sim, tmp_path):
    url = str(tmp_path / "s.zarr")
    build(sim, url)
    with Store(url).writing("crosstask", "text:sim"):
        line = one_line_failure(run(stage_args(sim)["windows"], url))
        assert "[lock]: another writer holds the lock: pid" in line and "stage text:sim" in line
        waited = run([*stage_args(sim)["windows"], "--wait", "0.2"], url)
        assert "after waiting 0.2 s" in one_line_failure(waited)
    assert run([*stage_args(sim)["windows"], "--wait", "5"], url).exit_code == 0
