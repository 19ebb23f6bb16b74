"""One writer per run directory: real ``clad-train`` and ``clad-exp`` processes on one directory,
and a checkpoint save on a full disk.

A second ``clad-train`` on an ``--out`` in use refuses in one line naming the first (pid, host),
a third with ``--wait`` waits and then resumes the finished run, and ``metrics.jsonl`` has no
duplicate rows; a killed run leaves no lock; a cell another ``clad-exp`` holds is left to it and
the run exits 1 listing it, as it does for a failed cell; a full disk during a save is one line
that keeps the last good ``last.pt``. The store is never written.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from builders.toy import DATASET
from click.testing import CliRunner

from clad.commands.exp import exp
from clad.commands.train import train as train_command
from clad.experiments.cells import expand
from clad.experiments.spec import load_spec
from clad.training import checkpoint
from security.cases import digest
from security.servers import wait_for

CLAD = "from clad.cli import main; main()"
TRAIN = ["train", "--dataset", DATASET, "--T", "3", "--preset", "tiny", "--device", "cpu"]
LONGER = ["--set", "train.diffusion.steps=40"]  # long enough to be caught holding the lock


@pytest.fixture(scope="module")
def store(tmp_path_factory, build_store) -> Path:
    return build_store(tmp_path_factory.mktemp("runs"), (3,))


def clad(*args: str, stdin: int | None = None) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
    return subprocess.Popen([sys.executable, "-c", CLAD, *args], stdin=stdin, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def finish(process: subprocess.Popen) -> tuple[int, str, str]:
    out, err = process.communicate(timeout=300)
    return process.returncode, out, err


def metric_rows(run: Path) -> list[tuple[str, int]]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [(r["stage"], r["step"]) for r in map(json.loads, lines)]


def test_a_second_train_refuses_naming_the_first_and_a_third_waits(store, tmp_path):
    run, before = tmp_path / "run", digest(store)
    args = [*TRAIN, "--store", str(store), "--out", str(run), *LONGER]
    first = clad(*args)
    wait_for(lambda: (run / ".writer.lock.json").is_file(), timeout=120)
    os.kill(first.pid, signal.SIGSTOP)  # frozen holding the lock: the refusal is certain
    try:
        code, _, err = finish(clad(*args))
        lines = err.strip().splitlines()
        assert code == 1 and len(lines) == 1, err
        host = socket.gethostname()
        assert lines[0].startswith(
            f"Error: {run} [--out]: another process writes here: pid {first.pid} on {host} "
            "(stage clad-train --method clad, since "
        ) and lines[0].endswith("; --wait SECONDS to wait"), lines[0]
        third = clad(*args, "--wait", "300")
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert finish(first)[0] == 0
    code, out, err = finish(third)
    assert code == 0 and "done:" in out, err  # it resumed the finished run: nothing to train
    rows = metric_rows(run)
    assert len(rows) == len(set(rows)) and ("diffusion", 40) in rows
    assert digest(store) == before


def test_a_killed_train_leaves_no_lock_behind(store, tmp_path):
    run = tmp_path / "run"
    args = [*TRAIN, "--store", str(store), "--out", str(run), *LONGER]
    first = clad(*args)
    wait_for(lambda: (run / ".writer.lock.json").is_file(), timeout=120)
    first.send_signal(signal.SIGKILL)
    first.wait(30)
    code, out, err = finish(clad(*args))
    assert code == 0 and "done:" in out, err


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_a_full_disk_during_a_save_is_one_line_that_keeps_last_pt(store, tmp_path, monkeypatch):
    run = tmp_path / "run"
    args = ["--store", str(store), *TRAIN[1:], "--out", str(run)]
    assert CliRunner().invoke(train_command, args).exit_code == 0
    good = (run / "checkpoints" / "last.pt").read_bytes()
    real_open = open

    def full_disk(file, mode="r", *rest, **kw):  # the temporary checkpoint lands on /dev/full
        if Path(file).name == ".last.pt.tmp":
            return real_open("/dev/full", mode, *rest, **kw)  # the kernel's own ENOSPC
        return real_open(file, mode, *rest, **kw)

    longer = [*args, "--set", "train.diffusion.steps=8"]
    with monkeypatch.context() as patched:
        patched.setattr(checkpoint, "open", full_disk, raising=False)
        result = CliRunner().invoke(train_command, longer)
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert (
        result.output.strip()
        .splitlines()[-1]
        .startswith(  # after the run's own lines
            f"Error: {run / 'checkpoints' / 'last.pt'}: no space left on device while saving; the "
            "previous last.pt is kept: free space, then re-run"
        )
    )
    assert (run / "checkpoints" / "last.pt").read_bytes() == good
    assert not (run / "checkpoints" / ".last.pt.tmp").exists()
    resumed = CliRunner().invoke(train_command, longer)  # the kept last.pt resumes
    assert resumed.exit_code == 0, resumed.output


GRID = f"""
datasets = ["{DATASET}"]
horizons = [3]
training_seeds = [0]
sampling_seeds = 1
device = "cpu"
[methods.clad]
preset = "tiny"
set = ["train.vae.lr=1e30"]  # a NaN loss: the cell fails
[methods.random]
"""


def test_a_failed_cell_makes_the_run_exit_1_listing_it(store, tmp_path):
    spec = tmp_path / "grid.toml"
    spec.write_text(GRID)
    out = tmp_path / "out"
    result = CliRunner().invoke(exp, ["run", str(spec), "--store", str(store), "--out", str(out)])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert lines[1] == "grid: a grid of 2 cells"  # the first of the run, after the threads line
    assert f"failed {DATASET}_kepp_T3_clad_s0: FloatingPointError: vae step" in result.output
    assert lines[-1] == f"Error: 1 of 2 cells not done: {DATASET}_kepp_T3_clad_s0 (failed)"


HOLD = """
import sys
from clad.training.lock import DirectoryLock
lock = DirectoryLock(sys.argv[1], "clad-exp cell (another run)").acquire(0.0)
print("held", flush=True)
sys.stdin.read()
"""


def test_a_cell_another_process_runs_is_left_to_it(store, tmp_path):
    spec = tmp_path / "grid.toml"
    spec.write_text(GRID.split("[methods.clad]")[0] + "[methods.random]\n")  # one cell
    out = tmp_path / "out"
    (cell,) = expand(load_spec(str(spec)), str(store))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(cell.path(out))], env=env,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert holder.stdout is not None and holder.stdout.readline() == "held\n"
    args = ["run", str(spec), "--store", str(store), "--out", str(out)]
    try:
        result = CliRunner().invoke(exp, args)
        assert result.exit_code == 1, result.output
        lines = result.output.strip().splitlines()
        assert any(
            line.startswith(f"busy {cell.key}: another process writes here: pid {holder.pid} ")
            for line in lines
        ), lines
        assert lines[-1].startswith(f"Error: 1 of 1 cells not done: {cell.key} (")
        assert not (cell.path(out) / "cell.json").exists()  # its state is the holder's to write
    finally:
        holder.communicate("", timeout=30)
    result = CliRunner().invoke(exp, args)
    assert result.exit_code == 0, result.output
    assert (cell.path(out) / "result.json").is_file()
