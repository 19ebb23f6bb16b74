"""ActionDiffusion's action-embedding noise on hand cases and against a loop-by-loop reading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clad.diffusion.layout import PlanLayout
from clad.planners.actiondiffusion.noise import ActionNoise, scale_embeddings

LAYOUT = PlanLayout(n_tasks=2, n_actions=4, obs_dim=3)  # W = 9
EMB = torch.tensor([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0], [20.0, 21.0, 22.0], [30.0, 31.0, 32.0]])


def test_embeddings_scale_to_minus_one_one_over_the_table():
    scaled = scale_embeddings(EMB)
    assert scaled.min() == -1 and scaled.max() == 1
    assert scaled[1, 0] == pytest.approx(2 * 10 / 32 - 1)


def test_multi_add_subsample_is_the_cumulative_sum_by_hand():
    noise = ActionNoise(LAYOUT, EMB, "multi_add", "subsample", seed=0)
    actions = torch.tensor([[1, 3, 0]])
    idx = noise.pattern(1, 3)[0]  # [T, A] indices into the 3 embedding dims
    out = noise(actions, torch.zeros(1, 3, 9))
    row0 = EMB[1, idx[0]]
    row1 = row0 + EMB[3, idx[1]]
    row2 = row1 + EMB[0, idx[2]]
    assert torch.equal(out[0, :, 2:6], torch.stack([row0, row1, row2]))
    assert torch.equal(out[0, :, :2], torch.zeros(3, 2))  # the task and obs blocks keep
    assert torch.equal(out[0, :, 6:], torch.zeros(3, 3))  # the Gaussian noise given


def _reference(layout, actions, gaussian, mode, placement, seed):
    """The noise read loop by loop from the description (docs/planners/actiondiffusion.md), one element at a time."""
    rng = np.random.RandomState(seed)
    out = gaussian.clone()
    c, a = layout.n_tasks, layout.n_actions
    dim = EMB.shape[1]
    for i in range(actions.shape[0]):
        for j in range(actions.shape[1]):
            act = int(actions[i, j])
            if placement == "subsample" and mode == "multi_add":
                idx = rng.randint(0, dim, a)
                for n in range(a):
                    prev = out[i, j - 1, c + n] if j > 0 else 0.0
                    out[i, j, c + n] = prev + EMB[act, idx[n]]
                continue
            low, high = (0, layout.width - dim) if placement == "subsample" else (c, c + a - dim)
            off = rng.randint(low, high)
            for d in range(dim):
                prev = out[i, j - 1, off + d] if (mode == "multi_add" and j > 0) else 0.0
                out[i, j, off + d] = prev + EMB[act, d]
    return out


@pytest.mark.parametrize("mode", ["multi_add", "single_add"])
def test_subsample_placement_equals_the_loop_reading(mode):
    torch.manual_seed(0)
    actions = torch.tensor([[0, 1, 2, 3], [3, 3, 1, 0]])
    gaussian = torch.randn(2, 4, LAYOUT.width)
    noise = ActionNoise(LAYOUT, EMB, mode, "subsample", seed=5)
    expected = _reference(LAYOUT, actions, gaussian, mode, "subsample", 5)
    assert torch.allclose(noise(actions, gaussian), expected)


@pytest.mark.parametrize("mode", ["multi_add", "single_add"])
def test_slice_placement_equals_the_loop_reading(mode):
    layout = PlanLayout(n_tasks=2, n_actions=7, obs_dim=3)  # A > Dt, as COIN's 778 > 512
    torch.manual_seed(1)
    actions = torch.tensor([[0, 1, 2], [3, 2, 2]])
    gaussian = torch.randn(2, 3, layout.width)
    noise = ActionNoise(layout, EMB, mode, "slice", seed=2)
    expected = _reference(layout, actions, gaussian, mode, "slice", 2)
    assert torch.allclose(noise(actions, gaussian), expected)


def test_every_batch_gets_the_same_pattern_and_a_smaller_batch_its_prefix():
    noise = ActionNoise(LAYOUT, EMB, "multi_add", "subsample", seed=3)
    big = noise.pattern(4, 3).copy()
    assert np.array_equal(noise.pattern(4, 3), big)
    assert np.array_equal(noise.pattern(2, 3), big[:2])
    fresh = ActionNoise(LAYOUT, EMB, "multi_add", "subsample", seed=3)
    assert np.array_equal(fresh.pattern(2, 3), big[:2])  # re-seeded per call in its code
