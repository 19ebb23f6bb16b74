"""Templates for the hostile-input suite, built once by the real writers and copied per case.

Each case copies a template store (and its inputs) into its own directory, swaps one input for
a hostile file and drives the real CLI; ``digest`` hashes every file under the store so a case
can prove the store is byte-identical afterwards.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.simulate.fmb import FmbGenerateConfig, generate_fmb
from pipeline.sources.base import IngestConfig
from pipeline.stages.ingest import run_ingest
from pipeline.store import Store
from security.cases import LENGTHS, Case, copy_template


@pytest.fixture(scope="session")
def features_template(tmp_path_factory, write_tables, write_files) -> Path:
    """An ingested toy store (``toy``) and a folder of valid S3D feature files."""
    root = tmp_path_factory.mktemp("features")
    write_tables(Store(root / "s.zarr"), "toy", LENGTHS)
    write_files(root / "in", LENGTHS)
    return root


@pytest.fixture
def features_case(features_template, tmp_path) -> Case:
    return copy_template(features_template, tmp_path)


@pytest.fixture(scope="session")
def fmb_template(tmp_path_factory) -> Path:
    """Three generated FMB episodes, already ingested into the store (dataset ``fmb``)."""
    root = tmp_path_factory.mktemp("fmb")
    config = FmbGenerateConfig(
        root / "in", episodes=3, image_size=16, cameras=("side_1",), depth=False
    )
    generate_fmb(config)
    run_ingest(Store(root / "s.zarr"), IngestConfig("fmb", root / "in"))
    return root


@pytest.fixture
def fmb_case(fmb_template, tmp_path) -> Case:
    return copy_template(fmb_template, tmp_path)


@pytest.fixture(scope="session")
def text_template(tmp_path_factory, write_base) -> Path:
    """A toy store with four actions, small S3D-format text weights and a valid dictionary."""
    root = tmp_path_factory.mktemp("text")
    write_base(Store(root / "s.zarr"), [10, 10], ["train", "test"], n_actions=4)
    (root / "in").mkdir()
    gen = torch.Generator().manual_seed(0)
    words = ["step", "0", "1", "2", "3"]
    shapes = {"word_embd.weight": (6, 4), "fc1.weight": (8, 4), "fc1.bias": (8,)}
    shapes |= {"fc2.weight": (5, 8), "fc2.bias": (5,)}
    state = {f"text_module.{k}": torch.randn(*s, generator=gen) for k, s in shapes.items()}
    torch.save(state, root / "in" / "s3d_howto100m.pth")
    np.save(root / "in" / "s3d_dict.npy", np.array(words, dtype=object), allow_pickle=True)
    return root


@pytest.fixture
def text_case(text_template, tmp_path) -> Case:
    return copy_template(text_template, tmp_path)
