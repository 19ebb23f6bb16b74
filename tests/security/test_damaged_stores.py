"""A store handed over by a collaborator, damaged by hand after the real writers built it.

The template is a toy store (6 videos, T = 3 windows materialised, a transitions table) and a
tiny trained run, built once. Each case copies it, damages one thing (most with the manifest's
checksums recomputed, as a careful collaborator would, so only the readers' own checks can
tell), and proves that the readers (``clad-train``, ``clad-eval``, the window store every
command reads through) and ``clad-data validate`` refuse in one line naming the file and the
field, without a hang, and that nothing in the copy changed (no run directory appears).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from builders.toy import DATASET
from click.testing import CliRunner

from clad.commands.evaluate import evaluate as eval_command
from clad.commands.train import train as train_command
from clad.data.windows import WindowStore
from pipeline.cli import main as data_main
from pipeline.stages.transitions import build_transitions
from pipeline.store import Store
from schemas import CladDataError, StoreError
from security.cases import assert_refused, digest

GROUP = f"{DATASET}/windows/kepp_T3"
TRAIN = ["--dataset", DATASET, "--T", "3", "--preset", "tiny", "--device", "cpu"]


@pytest.fixture(scope="module")
def template(tmp_path_factory, build_store, train_tiny) -> Path:
    root = tmp_path_factory.mktemp("damaged")
    store = build_store(root, (3,))
    build_transitions(Store(store), DATASET)
    train_tiny(store, root / "trained", 3)
    return root


@pytest.fixture
def case(template, tmp_path) -> Path:
    """A copy of the template: ``<case>/store.zarr``, ``<case>/trained``."""
    shutil.copytree(template, tmp_path / "case")
    return tmp_path / "case"


# -- damage, by hand ---------------------------------------------------------------------
def recompute_checksums(store: Path) -> None:
    """Make the manifest agree with the damaged bytes (what validate's checksums would miss)."""
    path = store / DATASET / "manifest.json"
    manifest = json.loads(path.read_text())
    for record in manifest["stages"].values():
        for name in record.get("checksums", {}):
            record["checksums"][name] = Store(store).checksum(DATASET, name)
    path.write_text(json.dumps(manifest))


def edit_array(store: Path, name: str, edit: Callable[[np.ndarray], None]) -> None:
    import zarr

    array = zarr.open_array(str(store), path=f"{GROUP}/{name}", mode="r+")
    values = np.asarray(array[:])
    edit(values)
    array[:] = values
    recompute_checksums(store)


def edit_metadata(store: Path, node: str, edit: Callable[[dict], None]) -> None:
    path = store / node / "zarr.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def edit_transitions(store: Path, column: str, value: int) -> None:
    """Rewrite the transitions table with one row whose ``column`` is ``value``."""
    path = store / DATASET / "tables" / "transitions.parquet"
    table = pq.read_table(path)
    row = {"from_action": 1, "to_action": 2, "count": 3, "first_seen": 0} | {column: value}
    extra = pa.table({f.name: pa.array([row[f.name]], f.type) for f in table.schema})
    pq.write_table(pa.concat_tables([table, extra.cast(table.schema)]), path)


def set_at(where: tuple, value: float) -> Callable[[np.ndarray], None]:
    def edit(values: np.ndarray) -> None:
        values[where] = value

    return edit


def chunk(store: Path, name: str) -> Path:
    return next(p for p in sorted((store / GROUP / name / "c").rglob("*")) if p.is_file())


# -- running the readers ------------------------------------------------------------------
def train_refuses(case: Path, *fragments: str, method: str = "clad") -> None:
    """clad-train refuses in one line, the copy unchanged; the run directory holds at most the
    lock a refusal after the lock leaves (KEPP reads its transitions under it)."""
    before, run = digest(case), case.parent / "run"
    args = ["--store", str(case / "store.zarr"), *TRAIN, "--method", method]
    result = CliRunner().invoke(train_command, [*args, "--out", str(run)])
    assert_refused(result, *fragments)
    assert digest(case) == before
    assert not run.exists() or [p.name for p in run.iterdir()] == [".writer.lock"]
    if method == "clad":  # every check of the windows comes before the run directory
        assert not run.exists()


def validate_reports(case: Path, *fragments: str) -> None:
    result = CliRunner().invoke(data_main, ["validate", "--store", str(case / "store.zarr")])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert any(all(f in line for f in fragments) for line in result.output.splitlines()), (
        result.output
    )


def run_cli(module: str, *args: str) -> subprocess.CompletedProcess:
    """A command in a real process with a timeout: a hang fails the test, never blocks it."""
    code = f"from {module} import main; main()"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=120, env=env)  # fmt: skip


# -- window arrays against the vocabularies ----------------------------------------------
IDS = {  # array, where, value -> what the refusal says
    "action-too-big": ("actions", (7, 1), 99, "1 ids outside [0, 5) (the actions table), e.g. row 7: 99"),
    "action-negative": ("actions", (0, 0), -1, "1 ids outside [0, 5) (the actions table), e.g. row 0: -1"),
    "task-1e9": ("task", (3,), 10**9, "1 ids outside [0, 2) (the tasks table), e.g. row 3"),
    "split-code": ("split", (5,), 7, "1 ids outside [0, 3) (the splits train, val, test)"),
    "obs-nan": ("obs", (4, 1, 2), np.nan, "1 NaN or infinite values, e.g. row 4"),
    "text-inf": ("text", (9, 0, 0), np.inf, "1 NaN or infinite values, e.g. row 9"),
    "norm-nan": ("obs_min", (0,), np.nan, "1 NaN or infinite values, e.g. row 0"),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(IDS))
def test_window_values_outside_the_vocabularies_are_refused(case, name):
    array, where, value, message = IDS[name]
    edit_array(case / "store.zarr", array, set_at(where, value))
    train_refuses(case, f"{GROUP}/{array} [{array}]: {message}")
    if array in ("actions", "task", "split", "obs_min"):  # validate reads these whole
        validate_reports(case, f"{GROUP}/{array} [{array}]", message)


def test_clad_eval_refuses_an_out_of_range_action_too(case):
    edit_array(case / "store.zarr", "actions", set_at((2, 2), 5))
    before = digest(case)
    args = ["--run", str(case / "trained"), "--store", str(case / "store.zarr"), "--device", "cpu"]
    assert_refused(CliRunner().invoke(eval_command, args), "[actions]: 1 ids outside [0, 5)")
    assert digest(case) == before


def test_a_streamed_store_checks_each_chunk_it_reads(case):
    edit_array(case / "store.zarr", "obs", set_at((50, 0, 0), np.nan))
    ws = WindowStore.open(case / "store.zarr", DATASET, "kepp", 3, memory_limit_bytes=0)
    assert not ws.in_memory
    ws.get(np.arange(10))  # a streamed get reads only its rows: these are finite
    with pytest.raises(StoreError, match=r"obs \[obs\]: 1 NaN or infinite values, e.g. row 50"):
        ws.get(np.array([3, 50]))
    with pytest.raises(StoreError, match="e.g. row 50"):
        list(ws.read([np.arange(10)]))  # read takes the whole chunk, row 50 with it


# -- what would read as zeros --------------------------------------------------------------
def test_a_deleted_chunk_is_refused_not_read_as_zeros(case):
    chunk(case / "store.zarr", "obs").unlink()
    recompute_checksums(case / "store.zarr")  # the manifest now agrees: only the chunks tell
    message = "c/0/0/0 [obs]: chunk not stored (0 of 1 are): it would read as the fill value 0.0"
    train_refuses(case, message)
    validate_reports(case, message)


def test_a_deleted_split_chunk_is_refused(case):
    chunk(case / "store.zarr", "split").unlink()
    recompute_checksums(case / "store.zarr")
    train_refuses(case, "split/c/0 [split]: chunk not stored")


def test_a_truncated_chunk_is_refused(case):
    path = chunk(case / "store.zarr", "actions")
    path.write_bytes(path.read_bytes()[:100])
    recompute_checksums(case / "store.zarr")
    train_refuses(case, "actions/c/0/0 [actions]: chunk of 100 bytes, expected 3072 (truncated?)")


def test_a_missing_text_array_is_refused_when_the_windows_have_text(case):
    shutil.rmtree(case / "store.zarr" / GROUP / "text")
    train_refuses(case, f"{GROUP}/text: no such array: re-run clad-data windows")


# -- metadata against the tables and the manifest, before anything is allocated ----------
def test_a_zarr_json_claiming_1e8_rows_is_refused_before_reading(case):
    edit_metadata(case / "store.zarr", f"{GROUP}/actions", lambda m: m.update(shape=[10**8, 3]))
    message = "actions [actions]: shape [100000000, 3], expected [72, 3]"
    train_refuses(case, message)
    validate_reports(case, f"{GROUP}/actions", "100000000 rows, table has 72")


def test_a_group_claiming_1e8_windows_is_refused(case):
    def claim(meta: dict) -> None:
        meta["attributes"]["n_windows"] = 10**8

    edit_metadata(case / "store.zarr", GROUP, claim)
    train_refuses(case, "[n_windows]: 100000000 windows, but the windows table's rows says 72")


def test_the_manifests_count_is_checked_too(case):
    path = case / "store.zarr" / DATASET / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["stages"]["materialise:kepp_T3"]["report"]["windows"] = 73
    path.write_text(json.dumps(manifest))
    train_refuses(case, "[n_windows]: 72 windows, but the manifest's count says 73")


# -- transitions ---------------------------------------------------------------------------
TRANSITIONS = {
    "negative-from": ("from_action", -1, "[from_action]: index out of range [0, 5): min -1"),
    "too-big-to": ("to_action", 5, "[to_action]: index out of range [0, 5)"),
    "negative-count": ("count", -4, "[count]: 1 counts below 1, e.g. -4"),
    "negative-rank": ("first_seen", -1, "[first_seen]: a negative rank"),  # KEPP's tie order
}


@pytest.mark.parametrize("name", sorted(TRANSITIONS))
def test_transitions_with_bad_ids_or_counts_are_refused_by_every_reader(case, name):
    column, value, message = TRANSITIONS[name]
    edit_transitions(case / "store.zarr", column, value)
    train_refuses(case, "transitions.parquet", message, method="kepp")
    ws = WindowStore.open(case / "store.zarr", DATASET, "kepp", 3)
    with pytest.raises(CladDataError, match=re.escape(message)):
        ws.transitions()  # SCHEMA reads its Viterbi matrix here, as KEPP its graph
    validate_reports(case, "transitions.parquet", message)


# -- committed, but its outputs are gone ---------------------------------------------------
def test_a_committed_transitions_stage_without_its_table(case):
    (case / "store.zarr" / DATASET / "tables" / "transitions.parquet").unlink()
    message = "committed by the transitions stage, but missing"
    train_refuses(case, "transitions.parquet [transitions]", message, method="kepp")
    validate_reports(case, "transitions.parquet", message)


def test_a_committed_materialise_stage_without_its_arrays(case):
    shutil.rmtree(case / "store.zarr" / GROUP)
    train_refuses(case, "committed in the manifest, but its arrays are missing")
    validate_reports(case, GROUP, "committed by the materialise:kepp_T3 stage, but missing")


# -- only regular files and directories, never a hang --------------------------------------
def _fifo(path: Path, outside: Path) -> None:
    path.unlink()
    os.mkfifo(path)


def _device(path: Path, outside: Path) -> None:
    path.unlink()
    try:
        os.mknod(path, stat.S_IFCHR | 0o600, os.makedev(1, 5))  # /dev/zero: endless
    except PermissionError:
        pytest.skip("creating a device node needs privileges")


def _link_out(path: Path, outside: Path) -> None:
    outside.write_bytes(path.read_bytes())
    path.unlink()
    path.symlink_to(outside)


SPECIAL = {"fifo": (_fifo, "a FIFO, not a regular file"), "device": (_device, "a device"),
           "link-out": (_link_out, "a link (to ")}  # fmt: skip


@pytest.mark.parametrize("kind", sorted(SPECIAL))
def test_validate_and_train_refuse_what_is_not_a_regular_file(case, kind):
    make, message = SPECIAL[kind]
    target = chunk(case / "store.zarr", "obs")
    make(target, case / "outside.bin")  # beside the store's copy, outside it
    before = digest(case)
    checked = run_cli("pipeline.cli", "validate", "--store", str(case / "store.zarr"))
    assert checked.returncode == 1 and "Traceback" not in checked.stderr, checked
    assert f"{target}: {message}" in checked.stdout, checked.stdout
    trained = run_cli("clad.cli", "train", "--store", str(case / "store.zarr"), *TRAIN,
                      "--out", str(case.parent / "run"))  # fmt: skip
    lines = trained.stderr.strip().splitlines()
    assert trained.returncode == 1 and len(lines) == 1 and message in lines[0], trained.stderr
    assert digest(case) == before and not (case.parent / "run").exists()


def test_a_fifo_manifest_is_one_line(case):
    _fifo(case / "store.zarr" / DATASET / "manifest.json", case / "outside.bin")
    trained = run_cli("clad.cli", "train", "--store", str(case / "store.zarr"), *TRAIN)
    lines = trained.stderr.strip().splitlines()
    assert trained.returncode == 1 and len(lines) == 1, trained.stderr
    assert "manifest.json [manifest]: a FIFO, not a regular file" in lines[0]
