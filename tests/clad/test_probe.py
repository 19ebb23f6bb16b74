"""The CPU guard: a full-size run on a CPU says, before training, how long it would take (from a
few timed steps) and how to train in minutes instead; the probe changes nothing the run computes."""

from __future__ import annotations

from dataclasses import replace

import torch
from builders.toy import DATASET

from clad.config import build_config
from clad.training.checkpoint import load_checkpoint
from clad.training.loop import train
from clad.training.probe import duration


def test_a_full_size_run_on_a_cpu_is_estimated_first_and_trains_the_same(tmp_path, build_store):
    store = build_store(tmp_path, (3,))
    runs = {}
    for preset in ("tiny", "paper"):
        base = {"data": {"store": str(store), "dataset": DATASET, "horizon": 3},
                "out_dir": str(tmp_path / preset), "train": {"device": "cpu"}}  # fmt: skip
        config = build_config("tiny", base=base, method="pdpp")
        lines: list[str] = []
        train(replace(config, preset=preset), report=lines.append)  # paper: named, tiny sizes
        runs[preset] = (
            lines,
            load_checkpoint(tmp_path / preset / "checkpoints/last.pt", weights="raw"),
        )
    tiny_lines, tiny = runs["tiny"]
    paper_lines, paper = runs["paper"]
    assert not any("on a CPU" in line for line in tiny_lines)
    (warning,) = [
        line for line in paper_lines if line.startswith("warning: the paper preset on a CPU")
    ]
    assert "for 10 steps (measured: 2 steps a stage" in warning  # classifier 4 + diffusion 6
    assert any(f"--dataset {DATASET} --setting kepp --T 3 --preset small --method pdpp" in line
               for line in paper_lines)  # fmt: skip
    for key, value in tiny.raw_state.items():  # the probe trained a copy, in a forked RNG
        assert torch.equal(value, paper.raw_state[key]), key


def test_durations_read_as_a_person_would_say_them():
    assert duration(30) == "30 s" and duration(600) == "10.0 minutes"
    assert duration(3 * 3600) == "3.0 hours" and duration(5 * 86400) == "5.0 days"
