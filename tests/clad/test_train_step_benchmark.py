"""``benchmarks/train_step.py`` at the ``tiny`` preset on the CPU: our side always, with the
peer's network; against the peers' own code where their checkouts are (``CLAD_PEERS``, else
``shared/peers`` beside the checkout: their repositories as published, with their extra
packages on ``PYTHONPATH``), skipped where they are not."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "train_step.py"
PEERS = Path(os.environ.get("CLAD_PEERS", ROOT.parent / "shared" / "peers"))
CHECKOUTS = {
    "pdpp": "PDPP", "actiondiffusion": "Action_diffusion", "kepp": "KEPP", "schema": "SCHEMA",
}  # fmt: skip


def _run(*args: str) -> list[str]:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--presets", "tiny", "--steps", "1", "--repeat", "1", *args],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout.splitlines()


def _rows(lines: list[str], method: str) -> list[list[str]]:
    return [line.split() for line in lines if line.startswith(f"{method} ") and "tiny" in line]


def test_ours_runs_the_peers_network_at_the_presets_sizes():
    lines = _run("--planners", "pdpp")
    (same,) = [line for line in lines if line.startswith("pdpp tiny: the peer's network:")]
    for override in ("model.unet.updown_kernel=2", "model.unet.zero_final=true"):
        assert override in same.split()
    # PDPP's GroupNorms have 32 groups: tiny's width 16 is raised to 32, before the groups
    assert same.index("model.unet.dim=32") < same.index("model.unet.n_groups=32")
    assert "train.grad_clip=0.0" in same.split() and "train.amp=false" in same.split()
    (row,) = _rows(lines, "pdpp")[1:]  # after the overrides' line: the timings' row
    assert float(row[2]) > 0 and float(row[3]) > 0  # ours: wall and CPU seconds a step
    assert not any(line.startswith("the peers' own") for line in lines)  # no --peer


@pytest.mark.skipif(not (PEERS / "PDPP").is_dir(), reason=f"no peers' checkouts in {PEERS}")
def test_the_peers_own_loops_on_the_same_network():
    present = [m for m, folder in CHECKOUTS.items() if (PEERS / folder).is_dir()]
    lines = _run("--planners", ",".join(present), "--peer", str(PEERS))
    peers_table = lines[lines.index(next(x for x in lines if x.startswith("the peers' own"))) :]
    for method in present:
        (row,) = _rows(peers_table, method)
        note = " ".join(row[10:])
        if ": needs " in note:  # their packages (einops, tensorboardX, pandas) not on the path
            pytest.skip(note)
        assert row[3] == row[2], note  # the same trained parameters both sides
        assert "DIFFER" not in note and "raised" not in note, note
        assert float(row[5]) > 0 and float(row[8]) > 0, note  # their wall and CPU s a step
