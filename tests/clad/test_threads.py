"""The thread policy: cores from affinity and cgroup quotas (v1, v2, in tmp files), the share of
jobs, the OpenMP wait policy a user's choice overrides, the commands' --threads."""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from clad.training import threads


def _write(path, text: str):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "cores"),
    [("200000 100000\n", 2.0), ("150000 100000", 1.5), ("max 100000\n", None), ("", None),
     ("garbage 100000", None), ("0 100000", None)],
)  # fmt: skip
def test_cgroup_v2_cpu_max(tmp_path, text, cores):
    assert threads.parse_cpu_max(_write(tmp_path / "cpu.max", text)) == cores


def test_cgroup_v1_quota_over_period(tmp_path):
    quota, period = tmp_path / "cpu.cfs_quota_us", tmp_path / "cpu.cfs_period_us"
    _write(period, "100000\n")
    assert threads.parse_cfs(_write(quota, "250000\n"), period) == 2.5
    assert threads.parse_cfs(_write(quota, "-1\n"), period) is None  # no limit
    assert threads.parse_cfs(tmp_path / "missing", period) is None


def test_available_cores_is_the_affinity_capped_by_the_quota_rounded_up(tmp_path, monkeypatch):
    monkeypatch.setattr(threads, "affinity_cores", lambda: 8)
    monkeypatch.setattr(threads, "_v2_files", lambda root: [root / "cpu.max"])
    assert threads.available_cores(tmp_path) == 8  # no cgroup files: the affinity
    _write(tmp_path / "cpu.max", "150000 100000")
    assert threads.available_cores(tmp_path) == 2
    _write(tmp_path / "cpu.max", "max 100000")
    _write(tmp_path / "cpu" / "cpu.cfs_quota_us", "50000")
    _write(tmp_path / "cpu" / "cpu.cfs_period_us", "100000")
    assert threads.available_cores(tmp_path) == 1  # v1 when v2 sets no limit
    _write(tmp_path / "cpu" / "cpu.cfs_quota_us", "1600000")
    assert threads.available_cores(tmp_path) == 8  # a quota above the affinity


def test_the_own_cgroup_v2_file_comes_first(tmp_path, monkeypatch):
    real = threads.Path.read_text

    def fake(path, *args, **kwargs):
        return "0::/user.slice/job\n" if str(path) == "/proc/self/cgroup" else real(path)

    monkeypatch.setattr(threads.Path, "read_text", fake)
    assert threads._v2_files(tmp_path) == [
        tmp_path / "user.slice/job/cpu.max",
        tmp_path / "cpu.max",
    ]


def test_the_share_of_jobs():
    assert threads.share(0, 1, available=6).threads == 6
    assert threads.share(0, 4, available=6).threads == 1
    assert threads.share(0, 8, available=6).threads == 1  # never 0
    assert threads.share(8, 2, available=6).threads == 4  # --threads: all jobs together
    assert "2 jobs" in threads.share(0, 2, available=4).describe()


def test_quiet_waits_leave_a_users_choice():
    env = {"OMP_WAIT_POLICY": "ACTIVE"}
    assert threads.quiet_waits(env) == {"KMP_BLOCKTIME": "0"}
    assert env == {"OMP_WAIT_POLICY": "ACTIVE", "KMP_BLOCKTIME": "0"}
    assert threads.quiet_waits(env) == {}


def test_configure_sets_torchs_threads():
    before = torch.get_num_threads()
    try:
        assert threads.configure(1).threads == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_clad_train_records_threads(tmp_path, make_windows_store):
    from builders.toy import DATASET

    from clad.commands.train import train as train_command

    store = make_windows_store(tmp_path / "store")
    out = tmp_path / "run"
    before = torch.get_num_threads()
    try:
        result = CliRunner().invoke(
            train_command,
            ["--store", store, "--dataset", DATASET, "--preset", "tiny", "--out", str(out),
             "--device", "cpu", "--threads", "1", "--set", "train.diffusion.steps=1"],
        )  # fmt: skip
    finally:
        torch.set_num_threads(before)
    assert result.exit_code == 0, result.output
    assert "| torch threads 1" in result.output
    assert json.loads((out / "config.json").read_text())["train"]["threads"] == 1
