"""The simulated world: task grammars, the merged action vocabulary, features and texts.

The world has structure, so that planning is learnable and language helps:

- each task has an ordered *grammar* of steps; some steps are optional (left out of a video with
  ``p_skip``), adjacent steps sometimes trade places (``p_swap``) and a step is sometimes done
  again right after itself (``p_repeat``). A few step names are shared by two tasks, so the merged
  action vocabulary is smaller than the number of (task, step) pairs, as in CrossTask;
- steps take time (a typical duration per task-step, varied per video) with pauses between them;
- the feature of second ``i`` (centre ``i + 0.5``) mixes the *appearance* of the step in
  progress, the cumulative *state* of the distinct actions completed so far, the task's *scene*,
  a *video* nuisance, and per-second noise (every vector has norm about 1 before its weight);
- the action text embeddings are the step appearances plus noise: video and text share one space,
  as S3D's joint video-text space does.

The action order is CrossTask's merged-vocabulary rule (that of ``actions_one_hot.json``): step
names in order of first appearance, tasks in ``tasks_primary.txt`` order, steps in list order.
Every function draws from the generator it is given; ``pipeline.simulate`` seeds them and writes
the files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pipeline.simulate import SimulateConfig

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
