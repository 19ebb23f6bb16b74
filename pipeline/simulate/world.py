"""The simulated world: task grammars, the merged action vocabulary, features and texts.

The world has structure, so that planning is learnable and language helps. Every function draws
from the generator it is given; ``pipeline.simulate.crosstask`` seeds them and writes the files.
Details: docs/data.md#the-simulated-default-dataset.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

# Names the generator draws from: tasks, the step names two tasks may share, and the verbs and
# objects that make every other step name. Text encoders see these strings.
TASK_NAMES = (
    "Make Pancakes", "Make Lemonade", "Grill Steak", "Make Fried Rice", "Build Shelves",
    "Change Bike Tire", "Make Tea", "Make Salad", "Bake Bread", "Repot Plant", "Jack Up Car",
    "Make Smoothie", "Paint Wall", "Make Omelette", "Clean Shoes", "Make Pizza", "Make Coffee",
    "Fix Faucet", "Make Sandwich", "Wrap Gift",
)  # fmt: skip
SHARED_NAMES = (
    "stir mixture", "pour water", "add salt", "add onion", "cut tomato", "wash hands",
    "tighten screw", "wipe surface", "add sugar", "heat pan", "pour milk", "add cheese",
)  # fmt: skip
VERBS = (
    "open", "close", "cut", "peel", "whisk", "pour", "place", "remove", "attach", "mix", "press",
    "fold", "rinse", "season", "measure", "spread", "flip", "sand", "pump", "lift",
)  # fmt: skip
OBJECTS = (
    "lid", "box", "bowl", "board", "lever", "bolt", "dough", "batter", "leaves", "bag", "valve",
    "wheel", "frame", "pot", "jar", "sheet", "cup", "filter", "handle", "tray", "crust", "stem",
    "brush", "tube",
)  # fmt: skip


@dataclass(frozen=True)
class SimulateConfig:
    """Settings of one simulated release; the defaults are the demo's dataset."""

    out: Path  # directory to create (not recorded: the files do not depend on it)
    seed: int = 0  # the one seed of everything
    tasks: int = 6  # number of tasks C (at most len(TASK_NAMES))
    videos_per_task: int = 40
    steps_per_task: tuple[int, int] = (6, 9)  # grammar length range, inclusive
    steps_per_video: tuple[int, int] = (4, 9)  # annotated segments per video, inclusive
    shared_steps: int = 4  # step names used by two tasks (merged into one action)
    p_optional: float = 0.35  # chance that a grammar step is optional
    p_skip: float = 0.5  # chance that a video leaves an optional step out
    p_swap: float = 0.08  # chance that two adjacent steps trade places
    p_repeat: float = 0.08  # chance that a step is done again right after itself
    step_seconds: tuple[float, float] = (6.0, 20.0)  # range of a task-step's typical duration
    gap_seconds: float = 4.0  # mean pause between steps, and before the first / after the last
    dim: int = 512  # feature and text dimension (S3D's 512)
    step_weight: float = 1.0  # appearance of the step in progress
    state_weight: float = 0.8  # cumulative state of the completed actions
    scene_weight: float = 0.6  # the task's scene
    video_weight: float = 0.8  # the video's nuisance (lighting, camera, person)
    frame_noise: float = 6.0  # per-second noise; the main difficulty knob
    text_noise: float = 0.6  # noise of a text embedding around its step appearance
    val_fraction: float = 0.15  # share of each task's videos listed in videos_val.csv
    test_fraction: float = 0.3  # share of each task's videos marked test in split.txt
    overwrite: bool = False  # replace an existing, non-empty ``out``

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        _check_range("steps_per_task", self.steps_per_task, 1)
        _check_range("steps_per_video", self.steps_per_video, 1)
        _check_range("step_seconds", self.step_seconds, 1.0)
        if not 1 <= self.tasks <= len(TASK_NAMES):
            raise ValueError(f"tasks: must be 1..{len(TASK_NAMES)}, got {self.tasks}")
        if self.videos_per_task < 1 or self.dim < 2:
            raise ValueError("videos_per_task and dim: must be >= 1 and >= 2")
        # at most the shortest grammar's length, so every task has room for every shared name
        most = 0 if self.tasks == 1 else min(len(SHARED_NAMES), self.steps_per_task[0])
        if not 0 <= self.shared_steps <= most:
            raise ValueError(f"shared_steps: must be 0..{most} for these tasks and grammars")
        if self.steps_per_video[0] > self.steps_per_task[1]:
            raise ValueError("steps_per_video: its minimum exceeds the longest grammar")
        for name in ("p_optional", "p_skip", "p_swap", "p_repeat", "val_fraction", "test_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name}: must be in [0, 1), got {getattr(self, name)}")
        for name in ("gap_seconds", "step_weight", "state_weight", "scene_weight",
                     "video_weight", "frame_noise", "text_noise"):  # fmt: skip
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")

    def to_json(self) -> dict[str, Any]:
        """The settings that determine the files (everything but ``out`` and ``overwrite``)."""
        record = asdict(self)
        del record["out"], record["overwrite"]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in record.items()}


def _check_range(name: str, value: tuple[float, float], low: float) -> None:
    if len(value) != 2 or not low <= value[0] <= value[1]:
        raise ValueError(f"{name}: must be (min, max) with {low} <= min <= max, got {value}")


@dataclass(frozen=True)
class Task:
    """One task of the world: its native id, name and grammar."""

    key: str  # CrossTask-style numeric id, e.g. "52907"
    name: str
    steps: tuple[str, ...]  # step names in grammar order (step number = position + 1)
    optional: tuple[bool, ...]  # per step: may a video leave it out
    typical_seconds: tuple[float, ...]  # per step: typical duration


@dataclass(frozen=True)
class World:
    """The tasks and the vectors that features and texts are made of (each row norm ~1)."""

    tasks: tuple[Task, ...]
    actions: tuple[str, ...]  # merged vocabulary: step names in first-appearance order
    appearance: np.ndarray  # [A, D] what a step looks like while it is done
    effect: np.ndarray  # [A, D] how a completed action changes the scene
    scene: np.ndarray  # [C, D] what a task's setting looks like

    def action_of(self, task: int, step: int) -> int:
        """Action index of step ``step`` (0-based) of task ``task``."""
        return self.actions.index(self.tasks[task].steps[step])


@dataclass(frozen=True)
class Video:
    """One simulated video: its annotated segments and its features."""

    task: int  # task index
    video_id: str
    steps: tuple[int, ...]  # 0-based step numbers into the task's grammar, in temporal order
    starts: tuple[float, ...]  # seconds
    ends: tuple[float, ...]
    features: np.ndarray  # float32 [n_seconds, D]


def _unit(rng: np.random.Generator, rows: int, dim: int) -> np.ndarray:
    """Random vectors of norm about 1 (float64 [rows, dim])."""
    return rng.standard_normal((rows, dim)) / np.sqrt(dim)


def build_world(config: SimulateConfig, rng: np.random.Generator) -> World:
    """Tasks, grammars, the merged vocabulary and the appearance / effect / scene vectors."""
    names = rng.permutation(len(TASK_NAMES))[: config.tasks]
    lengths = rng.integers(config.steps_per_task[0], config.steps_per_task[1] + 1, config.tasks)
    per_task: list[list[str]] = [[] for _ in range(config.tasks)]
    for shared in rng.permutation(len(SHARED_NAMES))[: config.shared_steps]:
        free = [t for t in range(config.tasks) if len(per_task[t]) < lengths[t]]
        for t in rng.choice(free, size=2, replace=False):
            per_task[t].append(SHARED_NAMES[shared])
    pairs = rng.permutation(len(VERBS) * len(OBJECTS))
    own = (f"{VERBS[p // len(OBJECTS)]} {OBJECTS[p % len(OBJECTS)]}" for p in pairs)
    tasks = []
    for t in range(config.tasks):
        while len(per_task[t]) < lengths[t]:
            per_task[t].append(next(own))
        steps = tuple(per_task[t][i] for i in rng.permutation(lengths[t]))
        optional = rng.random(lengths[t]) < config.p_optional
        typical = rng.uniform(*config.step_seconds, size=lengths[t])
        key = str(10000 + 997 * t + int(rng.integers(997)))  # distinct 5-digit ids
        tasks.append(Task(key, TASK_NAMES[names[t]], steps, tuple(map(bool, optional)),
                          tuple(float(round(s, 2)) for s in typical)))  # fmt: skip
    actions = tuple(dict.fromkeys(s for task in tasks for s in task.steps))
    n = len(actions)
    return World(
        tasks=tuple(tasks),
        actions=actions,
        appearance=_unit(rng, n, config.dim),
        effect=_unit(rng, n, config.dim),
        scene=_unit(rng, config.tasks, config.dim),
    )


def sample_steps(config: SimulateConfig, task: Task, rng: np.random.Generator) -> list[int]:
    """A video's step sequence drawn from the task grammar (rejection to the length range)."""
    low, high = config.steps_per_video
    for _ in range(1000):
        keep = [
            i for i, opt in enumerate(task.optional) if not (opt and rng.random() < config.p_skip)
        ]
        i = 0
        while i + 1 < len(keep):  # disjoint adjacent swaps
            if rng.random() < config.p_swap:
                keep[i], keep[i + 1] = keep[i + 1], keep[i]
                i += 1
            i += 1
        seq = [s for s in keep for _ in range(2 if rng.random() < config.p_repeat else 1)]
        if low <= len(seq) <= high:
            return seq
    raise ValueError(f"steps_per_video: task {task.name!r} rarely yields {low}..{high} steps")


def sample_video(
    config: SimulateConfig, world: World, task: int, video_id: str, rng: np.random.Generator
) -> Video:
    """Segments (durations and pauses) and the per-second features of one video."""
    spec = world.tasks[task]
    steps = sample_steps(config, spec, rng)
    starts, ends = [], []
    clock = 1.0 + rng.exponential(config.gap_seconds)
    for s in steps:
        length = max(1.0, spec.typical_seconds[s] * rng.lognormal(0.0, 0.25))
        starts.append(round(clock, 2))
        ends.append(round(clock + length, 2))
        clock = ends[-1] + rng.exponential(config.gap_seconds)
    n_seconds = int(np.ceil(ends[-1] + 2.0 + rng.exponential(config.gap_seconds)))
    actions = [world.action_of(task, s) for s in steps]
    features = _features(config, world, task, actions, starts, ends, n_seconds, rng)
    return Video(task, video_id, tuple(steps), tuple(starts), tuple(ends), features)


def _features(
    config: SimulateConfig,
    world: World,
    task: int,
    actions: list[int],
    starts: list[float],
    ends: list[float],
    n_seconds: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """float32 [n_seconds, D]: step + state + scene + video + noise at each second's centre."""
    centre = np.arange(n_seconds) + 0.5
    out = config.scene_weight * world.scene[task] + config.video_weight * _unit(rng, 1, config.dim)
    out = np.repeat(out, n_seconds, axis=0)
    done = np.zeros((n_seconds, len(world.actions)), dtype=bool)
    for a, start, end in zip(actions, starts, ends, strict=True):
        inside = (centre >= start) & (centre < end)
        look = world.appearance[a] + 0.3 * _unit(rng, 1, config.dim)[0]  # this instance's look
        out[inside] += config.step_weight * look
        done[centre >= end, a] = True
    # the state is the normalised sum of the effects of the distinct actions done so far
    scale = 1.0 / np.sqrt(len(world.tasks[task].steps))
    out += config.state_weight * scale * (done @ world.effect)
    out += config.frame_noise * _unit(rng, n_seconds, config.dim)
    return out.astype(np.float32)


def text_embeddings(config: SimulateConfig, world: World, rng: np.random.Generator) -> np.ndarray:
    """float32 [A, D]: each action's appearance plus noise (one shared video-text space)."""
    noise = config.text_noise * _unit(rng, len(world.actions), config.dim)
    return (world.appearance + noise).astype(np.float32)


# -- SCHEMA-style state descriptions ------------------------------------------------------
# How the texts are phrased; a description picks one at random (the language model's variety)
DONE = ("is done", "has been completed", "is finished")
NOT_DONE = ("has not been done yet", "is still to do", "is not finished")
P_WRONG = 0.1  # chance that a text names a wrong step or count (the language model's slips)


@dataclass(frozen=True)
class StateDescriptions:
    """SCHEMA's files for the world: texts and embeddings per (task, step) of the grammars."""

    descriptors: dict[str, dict[str, dict[str, Any]]]  # task -> step -> description/before/after
    features: np.ndarray  # float16 [S, 6, D]: rows 0-2 "before", 3-5 "after"; S task-steps
    rows: dict[str, int]  # "<Task name>_<step name>" -> 1-based row of ``features``


def state_descriptions(
    config: SimulateConfig, world: World, rng: np.random.Generator
) -> StateDescriptions:
    """The "before"/"after" of every task-step, from the state the world's features carry.

    A task's typical state before its step i is the grammar's steps 0..i-1 done (the cumulative
    state term of ``_features``); after it, step i is done too. Texts say so in words, with
    random phrasings and, with chance ``P_WRONG``, a wrong neighbour step or count. Embeddings
    are that state vector plus the step's appearance (what a frame at the step's start or end
    shows) plus ``text_noise``, as the action texts are made; one row per task-step, tasks in
    order, steps in grammar order (CrossTask's 133-row layout).
    """
    descriptors: dict[str, dict[str, dict[str, Any]]] = {}
    vectors: list[list[np.ndarray]] = []
    rows: dict[str, int] = {}
    for t, task in enumerate(world.tasks):
        descriptors[task.name] = {}
        scale = config.state_weight / np.sqrt(len(task.steps))
        done = np.zeros(config.dim)
        for i, step in enumerate(task.steps):
            descriptors[task.name][step] = _describe(task, i, rng)
            a = world.action_of(t, i)
            look = config.step_weight * world.appearance[a]
            after = done + scale * world.effect[a]
            vectors.append([look + done] * 3 + [look + after] * 3)
            done = after
            rows[f"{task.name}_{step}"] = len(rows) + 1
    clean = np.asarray(vectors)  # [S, 6, D]
    noise = config.text_noise * _unit(rng, clean.shape[0] * clean.shape[1], config.dim)
    features = (clean + noise.reshape(clean.shape)).astype(np.float16)
    return StateDescriptions(descriptors, features, rows)


def _describe(task: Task, i: int, rng: np.random.Generator) -> dict[str, Any]:
    """Step ``i``'s one-line description and its 3 "before" and 3 "after" states."""
    n, step = len(task.steps), task.steps[i]

    def named(j: int) -> str:  # step j, or with chance P_WRONG another one of the task
        return task.steps[int(rng.integers(n))] if rng.random() < P_WRONG else task.steps[j]

    def count(k: int) -> int:
        return k + int(rng.choice((-1, 1))) if rng.random() < P_WRONG else k

    def said(phrases: tuple[str, ...]) -> str:
        return phrases[int(rng.integers(len(phrases)))]

    prev = f"'{named(i - 1)}' {said(DONE)}." if i else "Nothing has been done yet."
    following = f"'{named(i + 1)}' {said(NOT_DONE)}." if i + 1 < n else "The task is complete."
    return {
        "description": f"{step.capitalize()} to {task.name.lower()}",
        "before": [
            f"'{step}' {said(NOT_DONE)}.",
            prev,
            f"{count(i)} of the {n} steps of {task.name.lower()} are done.",
        ],
        "after": [
            f"'{step}' {said(DONE)}.",
            following,
            f"{count(i + 1)} of the {n} steps of {task.name.lower()} are done.",
        ],
    }
