"""A DDP run (2 gloo ranks on CPU) killed mid-stage and resumed equals the uninterrupted run.

Bitwise: every tensor of ``last.pt`` and ``best.pt`` (weights, EMA, optimiser state, the ranks'
RNG states) and ``metrics.jsonl`` without its timestamps.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from builders.toy import DATASET

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow  # torchrun starts 3 processes per run: ~10 s each idle


def _torchrun(
    store: str, out: Path, script: list[str], kill_after: str = ""
) -> subprocess.CompletedProcess:
    # the repository first: a script's own folder (tests/) holds tests/clad, which must not stand
    # in for the package
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "CLAD_KILL_AFTER": kill_after,
        "PYTHONPATH": str(ROOT),
    }
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
               "--standalone", *script, "--store", store, "--dataset", DATASET,
               "--preset", "tiny", "--out", str(out), "--device", "cpu"]  # fmt: skip
    return subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)


def _tensors(value, prefix=""):
    """Every tensor in a checkpoint payload, by its path of keys."""
    if isinstance(value, torch.Tensor):
        yield prefix, value
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _tensors(item, f"{prefix}/{key}")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            yield from _tensors(item, f"{prefix}/{i}")


def _metrics(run: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if k != "time"} for row in rows]


def test_killed_ddp_run_resumes_to_the_uninterrupted_run_bitwise(tmp_path, make_windows_store):
    store = make_windows_store(tmp_path / "store", per_video=20)
    module = ["-m", "clad.commands.train"]
    whole = _torchrun(store, tmp_path / "whole", module)
    assert whole.returncode == 0, whole.stderr[-2000:]
    cut = tmp_path / "cut"
    killed = _torchrun(store, cut, ["tests/clad/ddp_kill.py"], kill_after="diffusion:5")
    assert killed.returncode != 0 and not (cut / "run.json").exists()
    last = torch.load(cut / "checkpoints" / "last.pt", weights_only=True)
    assert last["progress"] == {"vae": 4, "classifier": 4, "diffusion": 3}  # steps 4, 5 are lost
    resumed = _torchrun(store, cut, module)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    for name in ("last.pt", "best.pt"):
        want = dict(
            _tensors(torch.load(tmp_path / "whole" / "checkpoints" / name, weights_only=True))
        )
        got = dict(_tensors(torch.load(cut / "checkpoints" / name, weights_only=True)))
        assert got.keys() == want.keys()
        differ = [key for key in want if not torch.equal(got[key], want[key])]
        assert not differ, f"{name}: {len(differ)} of {len(want)} tensors differ, e.g. {differ[:3]}"
    assert _metrics(cut) == _metrics(tmp_path / "whole")  # no row twice, none missing
