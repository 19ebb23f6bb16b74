"""FMB-format episodes for tests and the demo (the real benchmark cannot be downloaded here).

One pickled dict per episode with the raw release's keys, in
``<out>/<episode type>/<episode id>.npy``; frames are small and drawn, not photographed. The same
seed gives byte-identical files. Details: docs/data.md#fmb-robot-episodes.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from schemas import InputError

CAMERAS = ("side_1", "side_2", "wrist_1", "wrist_2")
HZ = 10
RECORD_FILE = "generation.json"
SHAPES = {"1": "rectangle", "2": "round", "3": "oval", "4": "hexagon", "9": "star"}
COLORS = {"1": (120, 70, 40), "2": (200, 30, 30), "4": (220, 200, 40), "5": (40, 160, 60),
          "7": (30, 40, 150), "8": (120, 50, 160)}  # fmt: skip
# where things sit on the table, in [0, 1] x [0, 1] table coordinates
FIXTURE = np.array([0.75, 0.25])
BOARD = np.array([0.7, 0.75])


@dataclass(frozen=True)
class FmbGenerateConfig:
    """Settings of one generated FMB-format directory; the defaults are the demo's."""

    out: Path
    seed: int = 0
    episodes: int = 12  # spread over the three episode types
    image_size: int = 64  # H = W of every camera (the release's are 256)
    cameras: tuple[str, ...] = CAMERAS
    depth: bool = True  # also write obs/<camera>_depth
    run_steps: tuple[int, int] = (3, 7)  # timesteps per primitive run, MIN MAX (10 Hz)
    overwrite: bool = False

    def __post_init__(self) -> None:
        unknown = sorted(set(self.cameras) - set(CAMERAS))
        if unknown or not self.cameras:
            raise ValueError(f"cameras {unknown or '()'}: expected some of {CAMERAS}")
        if self.episodes < 2 or self.image_size < 16 or self.image_size % 2:
            raise ValueError("need episodes >= 2 and an even image_size >= 16")
        if not 1 <= self.run_steps[0] <= self.run_steps[1]:
            raise ValueError(f"run_steps {self.run_steps}: expected 1 <= MIN <= MAX")


# -- the primitive sequence of each episode type --------------------------------------------
def _plan(kind: str, rng: np.random.Generator) -> list[str]:
    """The primitive runs of one episode (no two neighbours alike)."""
    if kind == "single_object_manipulation":
        plan = ["grasp", "move_up"]
        if rng.random() < 0.5:  # put it down and take it again with a better grip
            plan += ["place_on_fixture", "regrasp", "move_up"]
        if rng.random() < 0.5:
            plan += ["rotate"]
        return plan + ["go_to_board", "insert", "move_up"]
    if kind == "single_object_manipulation/insert_only":
        return (["rotate"] if rng.random() < 0.5 else []) + ["go_to_board", "insert", "move_up"]
    plan = []  # a board: several objects in a row
    for _ in range(int(rng.integers(2, 4))):
        plan += ["grasp", "move_up"] + (["rotate"] if rng.random() < 0.3 else [])
        plan += ["go_to_board", "insert", "move_up"]
    return plan


EPISODE_TYPES = (
    "single_object_manipulation",
    "single_object_manipulation/insert_only",
    "multi_object_manipulation/board_1",
)


# -- the world state, one row per timestep -------------------------------------------------
@dataclass(frozen=True)
class Trajectory:
    primitive: np.ndarray  # str [T]
    gripper: np.ndarray  # float [T, 3]  x, y on the table, z height in [0, 1]
    obj: np.ndarray  # float [T, 3]  the object in hand or on the table
    angle: np.ndarray  # float [T]  object rotation (radians)
    closed: np.ndarray  # float [T]  gripper closure in [0, 1]
    inserted: np.ndarray  # int [T]  objects already in the board


_GOALS = {  # primitive -> (gripper goal x, y, z; None keeps the current value), closure
    "grasp": ((None, None, 0.05), 1.0),
    "regrasp": ((None, None, 0.05), 1.0),
    "move_up": ((None, None, 1.0), None),
    "place_on_fixture": ((*FIXTURE, 0.05), 0.0),
    "go_to_board": ((*BOARD, 0.8), None),
    "insert": ((*BOARD, 0.0), 0.0),
    "rotate": ((None, None, None), None),
}


def _trajectory(plan: list[str], rng: np.random.Generator, run_steps: tuple[int, int]):
    """Move gripper and object through the plan, one linear motion per primitive run."""
    grip = np.array([0.2, 0.5, 1.0])
    obj = np.array([*rng.uniform(0.15, 0.45, 2), 0.0])
    held = plan[0] != "grasp"  # insert-only episodes start with the object in hand
    angle, closed, inserted = 0.0, float(held), 0
    rows: list[tuple] = []
    for i, primitive in enumerate(plan):
        target, close = _GOALS[primitive]
        over = obj if primitive in ("grasp", "regrasp") else grip
        goal = np.array([over[j] if v is None else v for j, v in enumerate(target)])
        close = closed if close is None else close
        turn = np.pi / 2 if primitive == "rotate" else 0.0
        start, start_angle, start_close = grip, angle, closed
        n = int(rng.integers(run_steps[0], run_steps[1] + 1))
        for k in range(1, n + 1):
            f = k / n
            grip = start + f * (goal - start)
            angle, closed = start_angle + f * turn, start_close + f * (close - start_close)
            obj = grip.copy() if held else obj
            rows.append((primitive, grip, obj, angle, closed, inserted))
        held = closed > 0.5
        if primitive == "insert":
            inserted += 1
            if "grasp" in plan[i + 1 :]:  # the next object waits on the table
                obj, angle = np.array([*rng.uniform(0.15, 0.45, 2), 0.0]), 0.0
    return Trajectory(*(np.array(column) for column in zip(*rows, strict=True)))


# -- drawing ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Look:
    """What is fixed for an episode: table colour and texture, the object."""

    table: np.ndarray  # float [3] RGB
    texture: np.ndarray  # float [3]  frequency x, frequency y, phase
    color: np.ndarray  # float [3] RGB of the object
    shape: str  # SHAPES value


def _camera_grid(camera: str, size: int, grip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Table coordinates (x, y) [size, size] seen by each pixel of a camera."""
    u, v = np.meshgrid((np.arange(size) + 0.5) / size, (np.arange(size) + 0.5) / size)
    if camera == "side_1":
        return u, v
    if camera == "side_2":  # across the table, a little closer
        return 1.0 - (0.05 + 0.9 * u), 0.05 + 0.9 * v
    scale = 0.5 if camera == "wrist_1" else 0.35  # wrist cameras follow the gripper
    x, y = (u - 0.5) * scale, (v - 0.5) * scale
    if camera == "wrist_2":
        x, y = y, -x
    return grip[0] + x, grip[1] + y


def _shape_mask(x, y, centre, radius: float, angle: float, shape: str) -> np.ndarray:
    dx, dy = x - centre[0], y - centre[1]
    c, s = np.cos(angle), np.sin(angle)
    a, b = c * dx + s * dy, -s * dx + c * dy
    if shape == "round":
        return a * a + b * b < radius * radius
    if shape == "oval":
        return (a / radius) ** 2 + (b / (0.6 * radius)) ** 2 < 1
    if shape == "rectangle":
        return (np.abs(a) < radius) & (np.abs(b) < 0.5 * radius)
    if shape == "hexagon":
        turns = [np.abs(np.cos(t) * a + np.sin(t) * b) for t in (0, np.pi / 3, 2 * np.pi / 3)]
        return np.maximum.reduce(turns) < radius * 0.87
    spikes = 0.7 + 0.3 * np.cos(5 * np.arctan2(b, a))  # star
    return a * a + b * b < (radius * spikes) ** 2


def _draw(look: Look, traj: Trajectory, t: int, camera: str, size: int):
    """RGB float [size, size, 3] and depth float [size, size] (mm) of timestep t."""
    grip, obj = traj.gripper[t], traj.obj[t]
    x, y = _camera_grid(camera, size, grip)
    fx, fy, phase = look.texture
    shade = 1.0 + 0.12 * np.sin(fx * x + fy * y + phase)
    rgb = look.table[None, None, :] * shade[..., None]
    depth = np.full((size, size), 1000.0)
    layers: list[tuple[np.ndarray, tuple[int, int, int] | np.ndarray, float]] = [  # mask, RGB, mm
        (np.maximum(np.abs(x - FIXTURE[0]), np.abs(y - FIXTURE[1])) < 0.08, (150, 150, 150), 980),
        (np.maximum(np.abs(x - BOARD[0]), np.abs(y - BOARD[1])) < 0.12, (40, 40, 40), 990),
    ]
    for k in range(int(traj.inserted[t])):  # filled slots of the board
        slot = np.array([BOARD[0] - 0.07 + 0.07 * (k % 3), BOARD[1] - 0.05 + 0.07 * (k // 3)])
        layers.append((_shape_mask(x, y, slot, 0.025, 0.0, look.shape), look.color, 985))
    radius = 0.06 * (1.0 + 0.5 * obj[2])  # nearer the camera looks bigger
    layers.append((_shape_mask(x, y, obj, radius, traj.angle[t], look.shape), look.color,
                   970 - 300 * obj[2]))  # fmt: skip
    ring = 0.07 * (1.0 - 0.4 * traj.closed[t]) + 0.03 * grip[2]
    dist = np.hypot(x - grip[0], y - grip[1])
    layers.append((np.abs(dist - ring) < 0.015, (20, 20, 25), 950 - 400 * grip[2]))
    for mask, color, height in layers:
        rgb[mask] = color
        depth[mask] = height
    return rgb, depth


# -- one episode ----------------------------------------------------------------------------
def _proprioception(traj: Trajectory, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Robot state arrays consistent with the trajectory (shapes of the release)."""
    n = len(traj.primitive)
    half = traj.angle / 2  # tool orientation: a turn about z, as a quaternion (x, y, z, w)
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)], axis=1)
    pose = np.concatenate([traj.gripper, quat], axis=1)
    rate = np.gradient(traj.gripper, axis=0) * HZ
    spin = np.stack([np.zeros(n), np.zeros(n), np.gradient(traj.angle) * HZ], axis=1)
    arm = rng.normal(0, 1, (4, 7))  # a fixed smooth map from tool pose to joint angles
    q = np.tanh(np.concatenate([traj.gripper, traj.angle[:, None]], axis=1) @ arm)
    contact = np.clip(0.1 - traj.gripper[:, 2], 0, None) * 100
    force = np.stack([rng.normal(0, 0.2, n), rng.normal(0, 0.2, n), contact], axis=1)
    step = np.diff(pose, axis=0, append=pose[-1:])
    arrays = {
        "obs/q": q,
        "obs/dq": np.gradient(q, axis=0) * HZ,
        "obs/tcp_pose": pose,
        "obs/tcp_vel": np.concatenate([rate, spin], axis=1),
        "obs/tcp_force": force,
        "obs/tcp_torque": rng.normal(0, 0.05, (n, 3)),
        "obs/gripper_pose": traj.closed[:, None],
        "actions": np.concatenate([step[:, :3], spin * 0.1, traj.closed[:, None]], axis=1),
    }
    return {k: v.astype(np.float32) for k, v in arrays.items()}


def _episode(kind: str, config: FmbGenerateConfig, rng: np.random.Generator) -> dict[str, Any]:
    shape_id = str(rng.choice(list(SHAPES)))
    color_id = str(rng.choice(list(COLORS)))
    look = Look(
        table=rng.uniform(90, 230, 3),
        texture=np.array([*rng.uniform(4, 14, 2), rng.uniform(0, 2 * np.pi)]),
        color=np.array(COLORS[color_id], dtype=float),
        shape=SHAPES[shape_id],
    )
    traj = _trajectory(_plan(kind, rng), rng, config.run_steps)
    episode: dict[str, Any] = {}
    size = config.image_size
    for camera in config.cameras:
        drawn = [_draw(look, traj, t, camera, size) for t in range(len(traj.primitive))]
        rgb = np.stack([d[0] for d in drawn]) + rng.normal(0, 4, (len(drawn), size, size, 3))
        episode[f"obs/{camera}"] = np.clip(rgb, 0, 255).astype(np.uint8)
        if config.depth:
            depth = np.stack([d[1] for d in drawn]) + rng.normal(0, 2, (len(drawn), size, size))
            episode[f"obs/{camera}_depth"] = depth.astype(np.uint16)
    episode |= _proprioception(traj, rng)
    episode["primitive"] = traj.primitive.astype(str)
    episode["object_info"] = {
        "shape": shape_id,
        "color": color_id,
        "length": str(rng.choice(["L", "S"])),
        "size": str(rng.choice(["L", "M", "S"])),
    }
    return episode


# -- the directory --------------------------------------------------------------------------
@dataclass(frozen=True)
class FmbGenerated:
    """What was written."""

    out: Path
    episodes: tuple[Path, ...]  # relative to out
    timesteps: int  # summed over episodes


def generate_fmb(config: FmbGenerateConfig) -> FmbGenerated:
    """Write ``config.episodes`` FMB-format episodes under ``config.out`` (see the docstring)."""
    out = Path(config.out)
    if out.exists() and any(out.iterdir()):
        if not config.overwrite:
            raise InputError(out, "exists and is not empty (pass --overwrite)", "--out")
        shutil.rmtree(out)
    seeds = np.random.SeedSequence(config.seed).spawn(config.episodes)
    written, total = [], 0
    for index, seed in enumerate(tqdm(seeds, desc="episodes", unit="ep", disable=None)):
        kind = EPISODE_TYPES[index % len(EPISODE_TYPES)]
        episode = _episode(kind, config, np.random.default_rng(seed))
        rel = Path(kind) / f"episode_{index:04d}.npy"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        np.save(out / rel, np.array(episode, dtype=object), allow_pickle=True)
        written.append(rel)
        total += len(episode["primitive"])
    record = {"generator": "pipeline.simulate.fmb", **asdict(config), "out": None}
    record["episodes_written"] = [str(p) for p in written]
    (out / RECORD_FILE).write_text(json.dumps(record, indent=2, default=str) + "\n")
    return FmbGenerated(out, tuple(written), total)
