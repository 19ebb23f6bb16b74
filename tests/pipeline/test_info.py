"""``clad-data info``: the summary of a store written by real ingests."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from pipeline.cli import main

TINY = Path(__file__).parents[1] / "data" / "ingest"


def run(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def test_info_summarises_datasets_tables_splits_and_provenance(tmp_path):
    store = str(tmp_path / "s.zarr")
    assert run("ingest", "crosstask", "--raw", str(TINY / "crosstask"), "--store", store,
               "--split", "official").exit_code == 0  # fmt: skip
    assert run("ingest", "niv", "--raw", str(TINY / "niv"), "--store", store).exit_code == 0
    result = run("info", "--store", store)
    assert result.exit_code == 0, result.output
    out = result.output
    assert f"store {store}: 2 dataset(s)" in out
    crosstask, niv = out.split("\ncrosstask\n")[1].split("\nniv\n")
    assert "splits: train 2, test 2" in crosstask
    assert "drop rule: any_start_beyond" in crosstask
    assert "vocabulary merged: 3 actions" in crosstask
    lines = {line.split()[0]: line for line in crosstask.splitlines() if " rows " in line}
    assert set(lines) == {"tasks", "actions", "videos", "steps"}
    assert lines["steps"].split()[1] == "8"
    assert "schema 1.0" in lines["steps"] and "from stage ingest" in lines["steps"]
    assert '"split": "official"' in crosstask
    assert "annotations/ (4 files), tasks_primary.txt, videos_val.csv" in crosstask
    assert "splits: train 2, test 1" in niv and "drop rule: none" in niv
    assert "csvs/ (3 files), niv_task.json, pdpp_split/ (2 files)" in niv


def test_info_on_an_empty_store_is_one_line_error(tmp_path):
    result = run("info", "--store", str(tmp_path / "nothing.zarr"))
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"Error: {tmp_path / 'nothing.zarr'}: no datasets here: run clad-data ingest first"
    ]


def test_help_has_an_example():
    for command in ("info", "ingest"):
        result = run(command, "--help")
        assert result.exit_code == 0 and "Example:" in result.output
