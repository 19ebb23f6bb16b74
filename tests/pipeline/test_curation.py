"""The pure window rules (docs/design.md §3): hand-checked windows and hypothesis invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.curation import (
    KEPT,
    MISSING_FEATURES,
    NO_STEPS,
    TOO_FEW_FRAMES,
    goal_frames,
    make_windows,
    start_frames,
)


def _one_video(spans, n, setting, horizon, rule="none"):
    """Windows of a single video given as [(start_s, end_s), ...]; actions are 10, 11, ..."""
    starts = np.array([s for s, _ in spans], dtype=float)
    ends = np.array([e for _, e in spans], dtype=float)
    actions = np.arange(len(spans)) + 10
    return make_windows([0, len(spans)], starts, ends, actions, [n], rule, setting, horizon)


# -- hand-checked windows ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("setting", "goal"), [("pdpp", [17, 18, 19]), ("kepp", [17, 18, 19])], ids=["pdpp", "kepp"]
)
def test_end_clamped_video_goal_at_last_frame(setting, goal):
    # n = 20: the last step ends at ceil(24.2) = 25, clamped to 19 (the last frame), so both
    # settings take 17, 18, 19 (kepp because e' >= n - 1).
    w = _one_video([(2.4, 5.1), (6.0, 9.0), (12.7, 24.2)], 20, setting, 3)
    assert w.step_start.tolist() == [[2, 6, 12]]
    assert w.step_end.tolist() == [[6, 9, 19]]
    assert w.obs_goal.tolist() == [goal]
    assert w.end_clamped.tolist() == [False, False, True]


def test_goal_next_to_last_frame_and_inside():
    # n = 20, e = 18 = n - 2: kepp uses e-1..e+1 = 17..19; e = 10: 9..11; pdpp e-2..e.
    near = _one_video([(2, 4), (5, 6), (8, 17.5)], 20, "kepp", 3)
    assert near.obs_goal.tolist() == [[17, 18, 19]]
    inside = _one_video([(2, 4), (5, 6), (8, 10)], 20, "kepp", 3)
    assert inside.obs_goal.tolist() == [[9, 10, 11]]
    pdpp = _one_video([(2, 4), (5, 6), (8, 10)], 20, "pdpp", 3)
    assert pdpp.obs_goal.tolist() == [[8, 9, 10]]


@pytest.mark.parametrize(("setting", "start"), [("pdpp", [0, 1, 2]), ("kepp", [0, 1, 2])])
def test_start_at_second_zero(setting, start):
    w = _one_video([(0.0, 1.0), (1.5, 3.0), (4.0, 6.0)], 30, setting, 3)
    assert w.obs_start.tolist() == [start]


def test_start_inside_and_goal_near_zero():
    # s = 7: pdpp 7,8,9; kepp 6,7,8. An end e = 1 gives e' = max(2, e) = 2: pdpp 0,1,2, kepp 1,2,3.
    pdpp = _one_video([(7.2, 8.0), (0.0, 0.5), (0.2, 0.9)], 30, "pdpp", 3)
    kepp = _one_video([(7.2, 8.0), (0.0, 0.5), (0.2, 0.9)], 30, "kepp", 3)
    assert pdpp.obs_start.tolist() == [[7, 8, 9]] and kepp.obs_start.tolist() == [[6, 7, 8]]
    assert pdpp.obs_goal.tolist() == [[0, 1, 2]] and kepp.obs_goal.tolist() == [[1, 2, 3]]


def test_start_within_three_frames_of_the_end():
    # n = 10, s = 8: s + 3 > n, so both settings take the last 3 frames 7, 8, 9.
    for setting in ("pdpp", "kepp"):
        w = _one_video([(8.0, 9.0), (8.5, 9.0), (9.0, 9.5)], 10, setting, 3)
        assert w.obs_start.tolist() == [[7, 8, 9]]
        assert w.obs_goal.tolist() == [[7, 8, 9]]


@pytest.mark.parametrize("setting", ["pdpp", "kepp"])
def test_video_shorter_than_horizon_is_left_padded(setting):
    w = _one_video([(3.0, 5.0), (6.0, 8.0)], 40, setting, 5)
    assert w.actions.tolist() == [[10, 10, 10, 10, 11]]
    assert w.step_start.tolist() == [[3, 3, 3, 3, 6]]
    assert w.pad.tolist() == [3]
    # o_s from the (repeated) first step, o_g from the last real step.
    assert w.obs_start.tolist() == [[3, 4, 5] if setting == "pdpp" else [2, 3, 4]]
    assert w.obs_goal.tolist() == [[6, 7, 8] if setting == "pdpp" else [7, 8, 9]]


def test_stride_one_and_file_order_kept():
    # Steps out of time order and repeated stay as they are (no sorting, no de-duplication).
    w = _one_video([(20, 22), (5, 6), (5, 6), (30, 31)], 40, "pdpp", 3)
    assert w.actions.tolist() == [[10, 11, 12], [11, 12, 13]]
    assert w.step_start.tolist() == [[20, 5, 5], [5, 5, 30]]
    assert w.pad.tolist() == [0, 0]


# -- drop rules ----------------------------------------------------------------------------------


def _reasons(n_frames, rule):
    # video 0: steps ending 9.5 and 4 (last end ceil 4); video 1: no steps; video 2: start at 12
    offsets = [0, 2, 2, 3]
    starts, ends = np.array([1.0, 3.0, 12.0]), np.array([9.5, 4.0, 14.0])
    return make_windows(offsets, starts, ends, np.arange(3), n_frames, rule, "pdpp", 3)


def test_any_start_beyond_drops_a_video_with_a_step_starting_past_its_frames():
    w = _reasons([5, 30, 12], "any_start_beyond")
    assert w.drop_reason.tolist() == [KEPT, NO_STEPS, "any_start_beyond"]
    assert w.step_start.tolist() == [[1, 1, 3]]
    assert w.step_end.tolist() == [[4, 4, 4]]  # ceil(9.5) = 10 clamped to n - 1 = 4


def test_last_end_beyond_looks_only_at_the_last_step_in_file_order():
    # video 0's last step ends at 4 <= n = 4 (kept although its first ends at 10); both its
    # ends are then clamped to n - 1 = 3. video 2: 14 > 13.
    w = _reasons([4, 30, 13], "last_end_beyond")
    assert w.drop_reason.tolist() == [KEPT, NO_STEPS, "last_end_beyond"]
    assert w.end_clamped.tolist() == [True, True, False]


def test_missing_features_and_too_few_frames():
    w = _reasons([0, 0, 2], "none")
    assert w.drop_reason.tolist() == [MISSING_FEATURES, MISSING_FEATURES, TOO_FEW_FRAMES]
    assert len(w.video) == 0 and w.actions.shape == (0, 3)


def test_unknown_rule_and_setting_are_refused():
    with pytest.raises(ValueError, match="drop rule"):
        _reasons([5, 5, 5], "sometimes")
    with pytest.raises(ValueError, match="setting"):
        start_frames(np.array([1]), np.array([9]), "p3iv")
    with pytest.raises(ValueError, match="setting"):
        goal_frames(np.array([1]), np.array([9]), "p3iv")


# -- an independent per-video transcription of docs/design.md §3, and properties ---------------


def _reference(spans, n, rule, setting, horizon):
    """Windows of one video as a list of (actions, starts, ends, pad, o_s, o_g), or a reason."""
    if n <= 0:
        return MISSING_FEATURES
    if not spans:
        return NO_STEPS
    steps = [(math.floor(s), math.ceil(e), a) for a, (s, e) in enumerate(spans)]
    if rule == "any_start_beyond" and any(s >= n for s, _, _ in steps):
        return rule
    if rule == "last_end_beyond" and steps[-1][1] > n:
        return rule
    if n < 3:
        return TOO_FEW_FRAMES
    steps = [(min(s, n - 1), min(e, n - 1), a) for s, e, a in steps]
    pad = max(horizon - len(steps), 0)
    steps = [steps[0]] * pad + steps
    out = []
    for i in range(len(steps) - horizon + 1):
        window = steps[i : i + horizon]
        s, e = window[0][0], max(2, window[-1][1])
        if setting == "pdpp":
            o_s = [n - 3, n - 2, n - 1] if s + 3 > n else [s, s + 1, s + 2]
            o_g = [e - 2, e - 1, e]
        else:
            o_s = [0, 1, 2] if s == 0 else [s - 1, s, s + 1]
            o_s = [n - 3, n - 2, n - 1] if s + 3 > n else o_s
            o_g = [e - 2, e - 1, e] if e >= n - 1 else [e - 1, e, e + 1]
        columns = list(zip(*window, strict=True))
        out.append((list(columns[2]), list(columns[0]), list(columns[1]), pad, o_s, o_g))
    return out


span = st.tuples(st.floats(0, 60, allow_nan=False), st.floats(0, 8, allow_nan=False)).map(
    lambda t: (t[0], t[0] + t[1])
)
video = st.tuples(st.lists(span, max_size=8), st.integers(0, 70))


@settings(max_examples=150, deadline=None)
@given(
    videos=st.lists(video, max_size=6),
    rule=st.sampled_from(["any_start_beyond", "last_end_beyond", "none"]),
    setting=st.sampled_from(["pdpp", "kepp"]),
    horizon=st.integers(1, 7),
)
def test_matches_the_reference_and_keeps_the_invariants(videos, rule, setting, horizon):
    spans = [s for spans, _ in videos for s in spans]
    offsets = np.cumsum([0] + [len(s) for s, _ in videos])
    n_frames = np.array([n for _, n in videos], dtype=np.int64)
    starts = np.array([s for s, _ in spans], dtype=float)
    ends = np.array([e for _, e in spans], dtype=float)
    actions = np.concatenate([np.arange(len(s)) for s, _ in videos] + [np.zeros(0, int)])
    w = make_windows(offsets, starts, ends, actions, n_frames, rule, setting, horizon)
    for v, (video_spans, n) in enumerate(videos):
        expected = _reference(video_spans, n, rule, setting, horizon)
        rows = np.flatnonzero(w.video == v)
        if isinstance(expected, str):
            assert w.drop_reason[v] == expected and len(rows) == 0
            continue
        k = len(video_spans)
        assert w.drop_reason[v] == KEPT
        assert len(rows) == max(k - horizon + 1, 1)
        got = [
            (
                w.actions[r].tolist(),
                w.step_start[r].tolist(),
                w.step_end[r].tolist(),
                int(w.pad[r]),
                w.obs_start[r].tolist(),
                w.obs_goal[r].tolist(),
            )
            for r in rows
        ]
        assert got == expected
        frames = np.concatenate([w.step_start[rows], w.step_end[rows], w.obs_start[rows]], axis=1)
        assert frames.min() >= 0 and frames.max() < n and w.obs_goal[rows].max() < n
        assert (w.pad[rows] > 0).any() == (k < horizon)
        # consecutive windows overlap by T - 1 steps
        assert (w.step_start[rows][1:, :-1] == w.step_start[rows][:-1, 1:]).all()
        assert (w.actions[rows][1:, :-1] == w.actions[rows][:-1, 1:]).all()
    assert (np.diff(w.video) >= 0).all()  # windows come in video order
