"""The data API (``clad.data``): the README's "Use the store from your own model" block runs as
written on a fresh simulated store, and ``WindowDataset`` reads what ``WindowStore`` reads."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from clad.data import SPLITS, WindowDataset, WindowStore, plan_metrics
from clad.demo import build_store
from schemas import StoreError

ROOT = Path(__file__).resolve().parents[2]
WORLD = {"tasks": 2, "videos_per_task": 12, "dim": 32}


def readme_block(heading: str) -> str:
    """The first ```python block of the README section under ``heading``."""
    section = (ROOT / "README.md").read_text().split(f"## {heading}\n", 1)[1].split("\n## ")[0]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, f"README: no python block under {heading!r}"
    return match.group(1)


@pytest.fixture(scope="module")
def sim_store(tmp_path_factory) -> Path:
    """A fresh simulated store at ``features.zarr`` in its directory, as the README's is."""
    out = tmp_path_factory.mktemp("sim")
    build_store(out, WORLD, say=lambda _: None)
    return out


def test_the_readme_example_trains_a_model_of_ones_own(sim_store):
    code = readme_block("Use the store from your own model")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=sim_store, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert "('train', 'val', 'test')" in done.stdout and "PlanMetrics(sr=" in done.stdout


def test_items_are_named_tensors_of_the_stores_windows(sim_store):
    store = str(sim_store / "features.zarr")
    ds = WindowDataset(store, "crosstask", "kepp", T=3, split="test")
    ws = WindowStore.open(store, "crosstask", "kepp", 3)
    assert len(ds) == len(ws.split("test")) > 0
    item = ds[0]
    row = ws.get(ws.split("test")[:1])
    assert torch.equal(item["obs_start"], row.obs[0, 0]) and torch.equal(
        item["obs_goal"], row.obs[0, 1]
    )
    assert torch.equal(item["actions"], row.actions[0]) and item["actions"].shape == (3,)
    assert int(item["index"]) == int(ws.split("test")[0]) and item["task"].dtype == torch.int64
    batch = next(iter(DataLoader(ds, batch_size=4)))
    assert batch["obs_start"].shape == (4, ds.meta.obs_dim) and batch["actions"].shape == (4, 3)
    arrays = ds.arrays()
    assert arrays["obs"].shape == (len(ds), 2, ds.meta.obs_dim)
    np.testing.assert_array_equal(arrays["actions"], ws.labels.actions[ws.split("test")])
    assert len(ds.action_names) == ds.meta.n_actions and len(ds.task_names) == ds.meta.n_tasks
    assert SPLITS == ("train", "val", "test")
    assert plan_metrics(arrays["actions"], arrays["actions"], 8).sr == 100.0


def test_normalize_scales_with_the_train_range(sim_store):
    store = str(sim_store / "features.zarr")
    train = WindowDataset(store, "crosstask", "kepp", T=3, normalize=True).arrays()
    assert train["obs"].min() >= 0.0 and train["obs"].max() <= 1.0
    assert np.isclose(train["obs"].max(), 1.0) and np.isclose(train["obs"].min(), 0.0)
    raw = WindowDataset(store, "crosstask", "kepp", T=3)
    assert raw.norm.obs_min.shape == (raw.meta.obs_dim,)


def test_bad_requests_are_one_line(sim_store):
    store = str(sim_store / "features.zarr")
    with pytest.raises(ValueError, match="expected one of train, val, test"):
        WindowDataset(store, "crosstask", "kepp", T=3, split="dev")
    with pytest.raises(StoreError, match="clad-data windows"):
        WindowDataset(store, "crosstask", "kepp", T=6)
    with pytest.raises(IndexError):
        WindowDataset(store, "crosstask", "kepp", T=3, split="test")[10_000]
