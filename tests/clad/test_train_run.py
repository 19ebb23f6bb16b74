"""Runs one can repeat: ``clad-train --run RUN_DIR [--set ...]`` continues a run from its saved
``config.json`` with only the explicit changes; ``run.json`` records the code (clad's version,
the git commit and dirty flag of a checkout, the dependencies' versions) and the store's
absolute path."""

from __future__ import annotations

import json
import os

from builders.toy import DATASET
from click.testing import CliRunner

from clad.commands.train import train


def test_run_extends_a_run_with_its_saved_config(tmp_path, monkeypatch, build_store):
    store = build_store(tmp_path, (3,))
    monkeypatch.chdir(tmp_path)
    relative = os.path.relpath(store, tmp_path)
    first = ["--store", relative, "--dataset", DATASET, "--preset", "tiny", "--method", "pdpp",
             "--device", "cpu", "--seed", "3", "--out", "runs/p"]  # fmt: skip
    result = CliRunner().invoke(train, first)
    assert result.exit_code == 0, result.output
    saved = json.loads((tmp_path / "runs/p/config.json").read_text())
    summary = json.loads((tmp_path / "runs/p/run.json").read_text())
    assert saved["data"]["store"] == relative  # as the user gave it
    assert summary["store"]["path"] == str(store.resolve())
    code = summary["code"]
    assert code["clad"] and code["dependencies"]["torch"] and code["dependencies"]["numpy"]
    assert code["git"] is None or set(code["git"]) == {"commit", "dirty"}

    result = CliRunner().invoke(train, ["--run", "runs/p", "--set", "train.diffusion.steps=8"])
    assert result.exit_code == 0, result.output
    extended = json.loads((tmp_path / "runs/p/config.json").read_text())
    assert extended["train"]["diffusion"]["steps"] == 8 and extended["train"]["seed"] == 3
    assert extended["method"] == "pdpp" and extended["preset"] == "tiny"
    assert {k: v for k, v in extended.items() if k != "train"} == {
        k: v for k, v in saved.items() if k != "train"
    }
    assert json.loads((tmp_path / "runs/p/run.json").read_text())["progress"]["diffusion"] == 8

    dry = CliRunner().invoke(train, ["--run", "runs/p", "--set", "train.seed=4", "--dry-run"])
    assert dry.exit_code == 0 and "train.seed" in dry.output and "[--set]" in dry.output


def test_without_run_the_dataset_is_required():
    result = CliRunner().invoke(train, ["--preset", "tiny"])
    assert result.exit_code == 2 and "--dataset" in result.output
