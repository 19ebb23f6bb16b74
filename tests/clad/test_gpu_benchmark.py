"""``benchmarks/gpu.py`` is ready for a GPU: without one it says so and exits 0, and its CPU
smoke mode (``--device cpu --tiny``) runs every mode's code path."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # as on a machine without a GPU
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_without_a_gpu_it_is_skipped_in_one_line():
    result = _run()
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines() == [
        "no GPU: skipped (torch sees no CUDA device; --device cpu --tiny runs a smoke test)"
    ]


def test_the_cpu_smoke_mode_times_every_mode():
    result = _run(
        "--device", "cpu", "--tiny", "--planners", "pdpp", "--steps", "1", "--warmup", "1"
    )
    assert result.returncode == 0, result.stderr[-2000:]
    rows = {
        line.split()[1]: line.split()
        for line in result.stdout.splitlines()
        if line.startswith("pdpp")
    }
    assert set(rows) == {"fp32", "bf16", "compiled"}
    assert float(rows["fp32"][2]) > 0 and float(rows["compiled"][2]) > 0
    assert rows["fp32"][3] == "1.00" and "CUDA's only" in " ".join(rows["bf16"])
