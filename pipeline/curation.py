"""The window rules of docs/design.md §3, pure and vectorised: numpy arrays in, named arrays out.

Every function works on all steps (or windows) of all videos at once. Steps arrive in file order
grouped by video, as a CSR layout: video ``v`` owns step rows ``offsets[v]:offsets[v+1]``, with
times in feature frames. ``make_schema_windows`` is SCHEMA's own curation, the ``schema``
setting. Details: docs/data.md#windows-the-pdpp-and-kepp-settings,
docs/planners/schema.md#its-curation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.layout import M_FRAMES, SCHEMA, SETTINGS
from schemas.tables import DROP_RULES

# Bump when any rule below changes what a windows table holds (recorded in its metadata).
RULES_VERSION = "1"

# Reasons a video gives no windows (the ``reason`` column of the drops table).
MISSING_FEATURES = "missing_features"
NO_STEPS = "no_steps"
TOO_FEW_FRAMES = "too_few_frames"
TOO_FEW_STEPS = "too_few_steps"  # schema: fewer than T steps
STEPS_BEYOND_FEATURES = "steps_beyond_features"  # schema: every window has a step past the end
KEPT = ""

# How the schema setting turns step times into frames (videos metadata ``schema_rounding``)
ROUNDINGS = ("half_even", "truncate")
NO_FRAME = -1  # schema: an observation slot cut off by the video's edge


@dataclass(frozen=True)
class StepFrames:
    """Frame span of every step."""

    start: np.ndarray  # int64 [S]
    end: np.ndarray  # int64 [S]


@dataclass(frozen=True)
class ClampedSteps:
    """Step spans clamped into the video's frames, and which ends the clamp moved."""

    start: np.ndarray  # int64 [S]
    end: np.ndarray  # int64 [S]
    end_clamped: np.ndarray  # bool [S]


@dataclass(frozen=True)
class WindowSteps:
    """Which steps make each window."""

    video: np.ndarray  # int64 [W]  index into the videos
    steps: np.ndarray  # int64 [W, T]  global step rows, padding repeats the first step
    pad: np.ndarray  # int8 [W]  steps added by left padding


@dataclass(frozen=True)
class Windows:
    """Every window of a dataset for one setting and horizon, plus what was dropped."""

    video: np.ndarray  # int64 [W]  index into the videos
    actions: np.ndarray  # int32 [W, T]
    step_start: np.ndarray  # int32 [W, T]  frames after floor and clamp
    step_end: np.ndarray  # int32 [W, T]  frames after ceil and clamp
    pad: np.ndarray  # int8 [W]
    obs_start: np.ndarray  # int32 [W, M]  frames of o_s
    obs_goal: np.ndarray  # int32 [W, M]  frames of o_g
    drop_reason: np.ndarray  # str [V]  KEPT ("") for a video that gives windows
    end_clamped: np.ndarray  # bool [S]  ends moved by the clamp, kept videos only
    dropped_windows: int = 0  # single windows dropped (schema: a step past the features)


def step_video(offsets: np.ndarray) -> np.ndarray:
    """The video of every step row: int64 [S] from the CSR ``offsets`` [V+1]."""
    return np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))


def step_frames(start_s: np.ndarray, end_s: np.ndarray) -> StepFrames:
    """Seconds to frames: the start rounds down, the end rounds up."""
    return StepFrames(np.floor(start_s).astype(np.int64), np.ceil(end_s).astype(np.int64))


def drop_reasons(
    offsets: np.ndarray, frames: StepFrames, n_frames: np.ndarray, rule: str
) -> np.ndarray:
    """Why each video gives no windows (``KEPT`` when it does): str [V].

    ``n_frames`` is int [V], 0 for a video without features. ``rule`` is the dataset's drop rule:
    ``any_start_beyond`` drops a video any of whose steps has ``s >= n``, ``last_end_beyond``
    one whose last step (in file order) has ``e > n``, ``none`` adds nothing.
    """
    if rule not in DROP_RULES:
        raise ValueError(f"unknown drop rule {rule!r}; known: {', '.join(DROP_RULES)}")
    n_videos = len(offsets) - 1
    counts = np.diff(offsets)
    reasons = np.full(n_videos, KEPT, dtype=object)
    by_rule = _rule_breaks(offsets, frames, n_frames, rule)
    # Later assignments win: the most basic reason is the one reported.
    reasons[(n_frames < M_FRAMES) & (n_frames > 0)] = TOO_FEW_FRAMES
    reasons[by_rule] = rule
    reasons[counts == 0] = NO_STEPS
    reasons[n_frames <= 0] = MISSING_FEATURES
    return reasons


def _rule_breaks(
    offsets: np.ndarray, frames: StepFrames, n_frames: np.ndarray, rule: str
) -> np.ndarray:
    """bool [V]: the videos the dataset's drop rule removes."""
    n_videos = len(offsets) - 1
    if rule == "any_start_beyond":
        video = step_video(offsets)
        beyond = frames.start >= n_frames[video]
        return np.bincount(video[beyond], minlength=n_videos) > 0
    if rule == "last_end_beyond":
        has_steps = np.diff(offsets) > 0
        last = np.maximum(offsets[1:] - 1, 0)
        last_end = frames.end[last] if len(frames.end) else np.zeros(n_videos, np.int64)
        return has_steps & (last_end > n_frames)
    return np.zeros(n_videos, dtype=bool)


def clamp_steps(frames: StepFrames, n_step: np.ndarray) -> ClampedSteps:
    """Clamp every span into ``[0, n)``, with ``n_step`` the frame count of each step's video."""
    last = n_step - 1
    end = np.minimum(frames.end, last)
    start = np.clip(frames.start, 0, last)
    return ClampedSteps(start, end, end < frames.end)


def window_steps(offsets: np.ndarray, keep: np.ndarray, horizon: int) -> WindowSteps:
    """The steps of every window of the kept videos, in video order then window order.

    A video with ``k`` steps gives ``max(k - T + 1, 1)`` windows; when ``k < T`` its list is
    left-padded by repeating the first step ``T - k`` times. Window ``i`` takes padded steps
    ``i .. i+T-1``, i.e. real step ``max(i + j - pad, 0)`` at position ``j``.
    """
    videos = np.flatnonzero(keep)
    k = np.diff(offsets)[videos]
    per_video = np.maximum(k - horizon + 1, 1)
    pad = np.maximum(horizon - k, 0)
    video = np.repeat(videos, per_video)
    first_window = np.cumsum(per_video) - per_video
    i = np.arange(len(video)) - np.repeat(first_window, per_video)
    local = i[:, None] + np.arange(horizon)[None, :] - np.repeat(pad, per_video)[:, None]
    steps = offsets[video][:, None] + np.maximum(local, 0)
    return WindowSteps(video, steps, np.repeat(pad, per_video).astype(np.int8))


def start_frames(s: np.ndarray, n: np.ndarray, setting: str) -> np.ndarray:
    """The M = 3 frames of ``o_s``: int64 [W, 3] from the first step's start ``s`` [W].

    pdpp: ``s, s+1, s+2``; kepp: ``s-1, s, s+1`` (``0, 1, 2`` when ``s = 0``); both take the
    last 3 frames when ``s + 3 > n``; fmb: ``s, s, s``.
    """
    _check_setting(setting)
    if setting == "fmb":  # the first frame of the first action, repeated
        return np.repeat(s[:, None], M_FRAMES, axis=1)
    base = s if setting == "pdpp" else np.where(s == 0, 0, s - 1)
    base = np.where(s + M_FRAMES > n, n - M_FRAMES, base)
    return base[:, None] + np.arange(M_FRAMES)[None, :]


def goal_frames(e: np.ndarray, n: np.ndarray, setting: str) -> np.ndarray:
    """The M = 3 frames of ``o_g``: int64 [W, 3] from the last step's clamped end ``e`` [W].

    With ``e' = max(2, e)``: pdpp ``e'-2, e'-1, e'``; kepp ``e'-1, e', e'+1``, or
    ``e'-2, e'-1, e'`` when ``e' >= n - 1``; fmb: ``e, e, e``.
    """
    _check_setting(setting)
    if setting == "fmb":  # the last frame of the last action, repeated
        return np.repeat(e[:, None], M_FRAMES, axis=1)
    e = np.maximum(M_FRAMES - 1, e)
    base = e - 2
    if setting == "kepp":
        base = np.where(e >= n - 1, e - 2, e - 1)
    return base[:, None] + np.arange(M_FRAMES)[None, :]


def _check_setting(setting: str) -> None:
    if setting not in SETTINGS:
        raise ValueError(f"unknown setting {setting!r}; known: {', '.join(SETTINGS)}")
    if setting == SCHEMA:
        raise ValueError("the schema setting has its own rules: make_schema_windows")


def make_windows(
    offsets: np.ndarray,
    start_s: np.ndarray,
    end_s: np.ndarray,
    action: np.ndarray,
    n_frames: np.ndarray,
    rule: str,
    setting: str,
    horizon: int,
) -> Windows:
    """All windows of a dataset: the rules above, composed.

    ``offsets`` int [V+1] (CSR of the steps, file order within a video); ``start_s``, ``end_s``
    float [S] seconds; ``action`` int [S]; ``n_frames`` int [V], 0 without features.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    n_frames = np.asarray(n_frames, dtype=np.int64)
    frames = step_frames(np.asarray(start_s), np.asarray(end_s))
    reasons = drop_reasons(offsets, frames, n_frames, rule)
    keep = reasons == KEPT
    video_of_step = step_video(offsets)
    # Dropped videos may have n = 0; clamp with n >= 1 there (their spans are never used).
    clamped = clamp_steps(frames, np.maximum(n_frames[video_of_step], 1))
    chosen = window_steps(offsets, keep, horizon)
    n = n_frames[chosen.video]
    return Windows(
        video=chosen.video,
        actions=np.asarray(action, dtype=np.int32)[chosen.steps],
        step_start=clamped.start[chosen.steps].astype(np.int32),
        step_end=clamped.end[chosen.steps].astype(np.int32),
        pad=chosen.pad,
        obs_start=start_frames(clamped.start[chosen.steps[:, 0]], n, setting).astype(np.int32),
        obs_goal=goal_frames(clamped.end[chosen.steps[:, -1]], n, setting).astype(np.int32),
        drop_reason=reasons,
        end_clamped=clamped.end_clamped & keep[video_of_step],
    )


def schema_step_frames(start_s: np.ndarray, end_s: np.ndarray, rounding: str) -> StepFrames:
    """Seconds to frames as SCHEMA's loaders do: ``half_even`` is ``np.round`` (CrossTask),
    ``truncate`` is ``int()`` (COIN, NIV); the start and the end alike."""
    if rounding not in ROUNDINGS:
        raise ValueError(f"unknown rounding {rounding!r}; known: {', '.join(ROUNDINGS)}")
    to_frame = np.round if rounding == "half_even" else np.trunc
    return StepFrames(to_frame(start_s).astype(np.int64), to_frame(end_s).astype(np.int64))


def around(t: np.ndarray, n: np.ndarray) -> np.ndarray:
    """int64 [W, 3]: frames ``t-1, t, t+1`` (SCHEMA's M = 2 neighbourhood), ``NO_FRAME`` where
    one falls outside ``[0, n)``."""
    frames = t[:, None] + np.arange(-1, 2)[None, :]
    return np.where((frames >= 0) & (frames < n[:, None]), frames, NO_FRAME)


def make_schema_windows(
    offsets: np.ndarray,
    start_s: np.ndarray,
    end_s: np.ndarray,
    action: np.ndarray,
    n_frames: np.ndarray,
    rounding: str,
    horizon: int,
) -> Windows:
    """Every window of SCHEMA's curation (module docstring), in video order then window order.

    Arguments as ``make_windows``; ``obs_start`` / ``obs_goal`` hold ``NO_FRAME`` in the slots
    the video's edge cuts off, and ``pad`` and ``end_clamped`` are all zero.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    n_frames = np.asarray(n_frames, dtype=np.int64)
    frames = schema_step_frames(np.asarray(start_s), np.asarray(end_s), rounding)
    k, n_videos = np.diff(offsets), len(offsets) - 1
    n_step = n_frames[step_video(offsets)]
    past_end = (frames.end >= n_step) | (frames.start >= n_step)  # times are >= 0
    per_video = np.where(n_frames > 0, np.maximum(k - horizon + 1, 0), 0)
    video = np.repeat(np.arange(n_videos), per_video)
    first_window = np.cumsum(per_video) - per_video
    i = np.arange(len(video)) - np.repeat(first_window, per_video)
    steps = offsets[video][:, None] + i[:, None] + np.arange(horizon)[None, :]
    keep = ~past_end[steps].any(axis=1)
    video, steps = video[keep], steps[keep]
    reasons = np.full(n_videos, KEPT, dtype=object)
    reasons[np.bincount(video, minlength=n_videos) == 0] = STEPS_BEYOND_FEATURES
    reasons[k < horizon] = TOO_FEW_STEPS
    reasons[k == 0] = NO_STEPS
    reasons[n_frames <= 0] = MISSING_FEATURES
    n = n_frames[video]
    return Windows(
        video=video,
        actions=np.asarray(action, dtype=np.int32)[steps],
        step_start=frames.start[steps].astype(np.int32),
        step_end=frames.end[steps].astype(np.int32),
        pad=np.zeros(len(video), np.int8),
        obs_start=around(frames.start[steps[:, 0]], n).astype(np.int32),
        obs_goal=around(frames.end[steps[:, -1]], n).astype(np.int32),
        drop_reason=reasons,
        end_clamped=np.zeros(len(frames.end), bool),
        dropped_windows=int((~keep).sum()),
    )
