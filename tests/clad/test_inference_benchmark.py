"""``benchmarks/inference.py`` runs end to end on its built run (a few windows, one round): the
evaluation / training ratio of a cell and the sampler table come out, with the same plans every
way (it had broken silently when the store builder it shares with train_step.py changed)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "inference.py"


def test_it_prints_the_cell_ratio_and_the_sampler_table():
    args = ["--windows", "12", "--seeds", "2", "--repeat", "1", "--cell-steps", "10"]
    result = subprocess.run(
        [sys.executable, str(SCRIPT), *args, "--ddim-steps", "2", "--device", "cpu"],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    out = result.stdout
    assert "same plans every way: True" in out
    assert "cell: evaluation" in out and "training" in out
    assert any(line.startswith("| ddim:2 |") for line in out.splitlines())
