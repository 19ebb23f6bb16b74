"""The task classifier: shapes, argmax ties, learns a separable toy task, PDPP size."""

from __future__ import annotations

import pytest
import torch

from clad.config import ClassifierConfig, build_config
from clad.diffusion.classifier import TaskClassifier


def test_shapes_and_predict():
    clf = TaskClassifier(ClassifierConfig(hidden=8, wide=16), obs_dim=12, n_tasks=5)
    obs = torch.randn(7, 2, 12)
    assert clf(obs).shape == (7, 5)
    assert clf.predict(obs).dtype == torch.int64


def test_ties_go_to_the_lowest_index():
    clf = TaskClassifier(ClassifierConfig(hidden=8, wide=16), obs_dim=12, n_tasks=5)
    torch.nn.init.zeros_(clf.head.weight)
    torch.nn.init.zeros_(clf.head.bias)
    assert clf.predict(torch.randn(4, 2, 12)).tolist() == [0, 0, 0, 0]


def test_learns_a_separable_task():
    torch.manual_seed(0)
    centers = torch.randn(3, 12) * 3
    task = torch.randint(0, 3, (96,))
    obs = centers[task][:, None, :] + 0.3 * torch.randn(96, 2, 12)
    clf = TaskClassifier(ClassifierConfig(hidden=16, wide=32), obs_dim=12, n_tasks=3)
    opt = torch.optim.Adam(clf.parameters(), lr=1e-2)
    for _ in range(60):
        opt.zero_grad()
        torch.nn.functional.cross_entropy(clf(obs), task).backward()
        opt.step()
    assert (clf.predict(obs) == task).float().mean().item() > 0.95


def test_paper_size():
    with torch.device("meta"):
        clf = TaskClassifier(build_config("paper").model.classifier, obs_dim=1536, n_tasks=18)
    assert sum(p.numel() for p in clf.parameters()) / 1e6 == pytest.approx(7.09, abs=0.01)
