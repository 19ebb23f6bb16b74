"""The training step of every planner: the loop's step against the step before #22's item 1,
and against the peers' own code on the same windows and the same network.

    python benchmarks/train_step.py [--planners clad,pdpp,actiondiffusion,kepp,schema]
        [--presets small] [--steps 6] [--repeat 3] [--peer DIR] [--device cpu]

A windows store of CrossTask's sizes (A = 105, O = 3 x 512, Dt = 512, C = 2; T = 3) is built in a
temporary directory through the real writers, with the transitions (KEPP's graph) and state
descriptions (SCHEMA's, 512-d). For each planner and preset, its validated stage (CLAD's, PDPP's
and ActionDiffusion's diffusion, KEPP's plan model, SCHEMA's) is opened by the loop itself
(``clad.training.loop``) and timed three ways, alternated ``--repeat`` times:

- ``ours``: the loop's step (``_train_step``: batch, loss, backward, clip, AdamW in its fused
  kernel, the default, the loss kept on the device), the LR schedule and the multi-tensor EMA;
- ``before``: the same with the step before: AdamW's per-parameter loop (torch's choice on a
  CPU), ``float(loss)`` every step and the EMA one tensor at a time (``foreach``'s bits);
- ``foreach``: ours with ``train.optimizer=foreach`` (AdamW's multi-tensor kernels, the default
  before the fused one: the per-parameter loop's bits).

A planner with a peer is opened with the overrides that make its network and step the peer's
at the preset's sizes (``peers.same_network``: kernel, zero-init, clipping, weight decay, ...),
printed one line per planner. Each time is wall and process CPU seconds a step (the GPU's queue
drained before each reading); the data share is the time spent getting the batch over the
step's. With ``--peer DIR`` (a folder of reference checkouts, outside this tree: ``PDPP``,
``Action_diffusion``, ``KEPP``, ``SCHEMA``) each planner's peer is built at the same sizes and
its own training loop timed on the same batches (``benchmarks/peers.py``), with both sides'
trained parameters (a mismatch is flagged in the note) and the ratios peer/ours of wall and CPU
time; a peer that is absent, needs a missing package or fails is named with the reason. The
default preset is ``small``; ``paper`` is tens of seconds a step on a small CPU.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
# the tests' builders are imported by name from tests/; the repository goes before it, or its
# tests/pipeline folder would shadow the pipeline package as a namespace package whenever the
# project is installed editable rather than on the path (a fresh clone's .venv)
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

PLANNERS = ("clad", "pdpp", "actiondiffusion", "kepp", "schema")
STATES_DIM = 512


@dataclass(frozen=True)
class BenchConfig:
    planners: tuple[str, ...] = PLANNERS
    presets: tuple[str, ...] = ("small",)
    steps: int = 6  # timed steps per measurement (after one untimed)
    repeat: int = 3  # alternated rounds; medians reported
    peer: str = ""  # folder of the peers' checkouts ("": ours only)
    device: str = "cpu"


# -- the store -----------------------------------------------------------------------------
def build_store(root: Path, n_videos: int = 40, per_video: int = 40, test_every: int = 0) -> str:
    """CrossTask-size windows (T = 3, every 5th video val; every ``test_every``-th test when
    given: benchmarks/inference.py's), transitions and states."""
    # the tests' toy-store writers (the functions behind the fixtures of tests/builders/stores.py:
    # no pytest session here), at CrossTask's sizes
    from builders import stores as mh

    from pipeline.stages.materialise import materialise_windows
    from pipeline.stages.states import StatesConfig, import_states
    from pipeline.stages.transitions import build_transitions
    from pipeline.store import Store

    mh.DIM, mh.N_ACTIONS, mh.TEXT_DIM = 512, 105, 512
    lengths = [60 + i for i in range(n_videos)]
    splits = [
        "test" if test_every and i % test_every == 0 else "train" if i % 5 else "val"
        for i in range(n_videos)
    ]
    store = Store(root / "bench.zarr")
    mh._write_base(store, lengths, splits, n_actions=105)
    mh._write_features(store, lengths)
    mh._write_windows(store, lengths, splits, per_video, 3)
    mh._write_text(store, root)
    materialise_windows(store, mh.DATASET, "kepp", 3)
    build_transitions(store, mh.DATASET)
    descriptors, features = _descriptors(root, 105)
    import_states(store, StatesConfig(mh.DATASET, descriptors, features=features, name="bench"))
    return str(root / "bench.zarr")


def _descriptors(root: Path, n_actions: int) -> tuple[Path, Path]:
    """SCHEMA's released layout for the toy tasks (actions alternate between A and B)."""
    entry = {"description": "d", "before": ["b0", "b1", "b2"], "after": ["a0", "a1", "a2"]}
    tasks = {
        name: [f"step {a}" for a in range(n_actions) if a % 2 == t] for t, name in enumerate("AB")
    }
    path = root / "descriptors.json"
    path.write_text(json.dumps({t: dict.fromkeys(steps, entry) for t, steps in tasks.items()}))
    rows = np.random.default_rng(0).normal(size=(n_actions, 6, STATES_DIM)).astype(np.float16)
    np.save(root / "states.npy", rows)
    return path, root / "states.npy"


# -- our step, and the step before ---------------------------------------------------------
@dataclass
class Opened:
    """A planner's validated stage opened by the loop, ready for steps."""

    run: Any  # clad.training.loop.Run
    sr: Any  # its StageRun
    data_time: list[float]  # seconds spent in run.batches, appended per call


def stage_base(method: str, url: str, out: Path, device: str) -> dict[str, Any]:
    """The config's tables the benchmark sets: the store, the run's folder, the device."""
    base: dict[str, Any] = {
        "data": {"store": url, "dataset": "toy", "horizon": 3},
        "out_dir": str(out),
        "train": {"device": device},
    }
    if method == "schema":
        base["model"] = {"schema": {"states": "bench"}}
    return base


def open_stage(
    method: str, preset: str, url: str, out: Path, device: str, *overrides: str
) -> Opened:
    from clad.config import build_config
    from clad.planners.base import TrainWindows
    from clad.training import ddp
    from clad.training.loop import _start_stage, open_run
    from clad.training.parts import EMA

    config = build_config(
        preset, method=method, base=stage_base(method, url, out, device), overrides=overrides
    )
    ctx = ddp.DistContext(0, 1, 0, torch.device(device))
    run = open_run(config, ctx, resume=False, report=lambda _: None)
    stage = next(s for s in run.state.planner.stages(config.train) if s.validates)
    if stage.before is not None:
        stage.before()
    if stage.ema:
        train = config.train
        run.state.ema = EMA(run.state.planner, train.ema_decay, train.ema_every, 0)
    if stage.prepare is not None:  # KEPP's plan model: the step model's paths, once
        averaged = run.state.ema.model if run.state.ema is not None else None
        stage.prepare(TrainWindows(lambda: run.batches.in_order(run.splits.train), averaged))
    opened = Opened(run, _start_stage(run, stage), [])
    batches = run.batches

    def timed_batches(name: str, step: int):
        t0 = time.perf_counter()
        batch = batches(name, step)
        opened.data_time.append(time.perf_counter() - t0)
        return batch

    run.batches = timed_batches  # what _train_step calls for its batch
    return opened


def ours(o: Opened, step: int) -> None:
    from clad.training.loop import _train_step

    run, sr = o.run, o.sr
    _train_step(run, sr, step)
    sr.scheduler.step()
    if sr.stage.ema:
        run.state.ema.update(run.state.planner, sr.stage.module, step + 1)
    if (step + 1) % run.config.train.check_every == 0:
        sr.watch.check()


def before(o: Opened, step: int) -> None:
    """The loop's step before item 1 (its code, kept here as the baseline)."""
    import math

    run, sr = o.run, o.sr
    batch = run.batches(sr.stage.name, step)
    out = sr.stage.loss(sr.forward, batch)
    sr.optimizer.zero_grad(set_to_none=True)
    out.loss.backward()
    if run.config.train.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(sr.params, run.config.train.grad_clip)
    sr.optimizer.step()
    value = float(out.loss.detach())
    if not math.isfinite(value):
        raise FloatingPointError(f"{sr.stage.name} step {step}: loss is {value}")
    sr.scheduler.step()
    ema, n = run.state.ema, step + 1
    if sr.stage.ema and ema is not None and n % ema.every == 0:
        with torch.no_grad():
            average = ema.model.get_submodule(sr.stage.module)
            model = run.state.planner.get_submodule(sr.stage.module)
            for avg, new in zip(average.parameters(), model.parameters(), strict=True):
                avg.lerp_(new, 1.0 - ema.decay)
            for buffer, value_ in zip(average.buffers(), model.buffers(), strict=True):
                buffer.copy_(value_)


def as_before(o: Opened) -> Opened:
    """``o`` with AdamW's per-parameter loop, as the loop made it before."""
    sr = o.sr
    optim = sr.stage.optim
    sr.optimizer = torch.optim.AdamW(
        sr.params, lr=optim.lr, weight_decay=optim.weight_decay, foreach=False
    )
    from clad.training.parts import lr_factor

    sr.scheduler = torch.optim.lr_scheduler.LambdaLR(sr.optimizer, lr_factor(optim))
    return o


def measure(
    step_fn: Callable[[int], None], data_time: list[float], steps: int, start: int, clock: Any
) -> tuple[Any, float]:
    """(wall and CPU seconds per step, data share) over ``steps`` steps after one untimed."""
    step_fn(start)
    data_time.clear()
    t0 = clock.now()
    for step in range(start + 1, start + 1 + steps):
        step_fn(step)
    timing = clock.per_step(t0, clock.now(), steps)
    return timing, sum(data_time) / (timing.wall * steps)


# -- the run -------------------------------------------------------------------------------
def run_bench(config: BenchConfig) -> None:
    import peers

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        url = build_store(Path(tmp))
        rows = []
        for preset in config.presets:
            for method in config.planners:
                rows.append(_one(config, method, preset, url, Path(tmp), peers))
    where = torch.cuda.get_device_name() if config.device == "cuda" else "CPU"
    print(f"\ntraining step, {where}, torch threads {torch.get_num_threads()}, CrossTask sizes, "
          f"medians of {config.repeat} rounds alternated, {config.steps} steps each")  # fmt: skip
    for r in rows:
        if r["overrides"]:
            print(f"{r['method']} {r['preset']}: the peer's network: {' '.join(r['overrides'])}")
    head = f"{'planner':<16} {'preset':<6} {'ours s':>8} {'ours cpu':>8} {'before s':>9}"
    print(f"{head} {'before/ours':>11} {'foreach s':>9} {'foreach/ours':>12} {'data %':>7}")
    for r in rows:
        ours = r["ours"]
        print(
            f"{r['method']:<16} {r['preset']:<6} {ours.wall:8.3f} {ours.cpu:8.3f} "
            f"{r['before'].wall:9.3f} {r['before'].wall / ours.wall:11.2f} "
            f"{r['foreach'].wall:9.3f} {r['foreach'].wall / ours.wall:12.2f} {100 * r['share']:7.2f}"
        )
    if config.peer:
        _print_peers(rows)


def _print_peers(rows: list[dict]) -> None:
    """Ours against the peer's own loop: parameters trained, wall and CPU seconds a step."""
    print("\nthe peers' own training code on the same batches (params: trained ones)")
    head = f"{'planner':<16} {'preset':<6} {'params':>9} {'peer params':>11} {'ours s':>8}"
    head += f" {'peer s':>8} {'peer/ours':>9} {'ours cpu':>8} {'peer cpu':>8} {'cpu peer/ours':>13}"
    print(f"{head}  peer")
    for r in rows:
        ours, peer = r["ours"], r["peer"]
        theirs = (
            f"{r['peer_params'][0]:11,} {ours.wall:8.3f} {peer.wall:8.3f} "
            f"{peer.wall / ours.wall:9.2f} {ours.cpu:8.3f} {peer.cpu:8.3f} {peer.cpu / ours.cpu:13.2f}"
            if peer is not None
            else f"{'-':>11} {ours.wall:8.3f} {'-':>8} {'-':>9} {ours.cpu:8.3f} {'-':>8} {'-':>13}"
        )
        print(f"{r['method']:<16} {r['preset']:<6} {r['params']:9,} {theirs}  {r['note']}")


def _one(config: BenchConfig, method: str, preset: str, url: str, tmp: Path, peers) -> dict:
    where = tmp / f"{method}_{preset}"
    base = stage_base(method, url, where, config.device)
    same = peers.same_network(method, preset, base)  # the peer's network, at the preset's sizes
    mine = open_stage(method, preset, url, where / "ours", config.device, *same)
    old = as_before(open_stage(method, preset, url, where / "old", config.device, *same))
    foreach = open_stage(
        method, preset, url, where / "foreach", config.device, *same, "train.optimizer=foreach"
    )
    theirs = None
    if config.peer:
        planner = mine.run.state.planner
        theirs = peers.PeerStep.open(config.peer, method, planner, config.device, where / "peer")
    clock = peers.Clock(config.device)
    times: dict[str, list[Any]] = {"ours": [], "before": [], "foreach": [], "peer": []}
    shares = []
    paths = [("ours", mine), ("before", old), ("foreach", foreach)]
    for round_ in range(config.repeat):
        start = round_ * (config.steps + 1)
        for name, o in paths[round_ % 3 :] + paths[: round_ % 3]:  # each path first in turn
            fn = (lambda s, o=o: before(o, s)) if name == "before" else (lambda s, o=o: ours(o, s))
            timing, share = measure(fn, o.data_time, config.steps, start, clock)
            times[name].append(timing)
            shares.append(share) if name == "ours" else None
        if theirs is not None and theirs.ready:
            batches = [
                mine.run.batches(mine.sr.stage.name, start + k) for k in range(config.steps + 1)
            ]
            timing = theirs.time(batches, clock)
            times["peer"].append(timing) if timing is not None else None
    row = {name: _median(t, peers.Timing) if t else None for name, t in times.items()}
    params = sum(p.numel() for p in mine.sr.params if p in mine.sr.optimizer.state)
    row |= {"method": method, "preset": preset, "share": statistics.median(shares)}
    row |= {"overrides": same, "params": params, "note": theirs.note if theirs else ""}
    if row["peer"] is not None:
        assert theirs is not None  # timed
        row["peer_params"] = trained, total = theirs.params()
        if trained != params:  # not the same network: flagged first
            row["note"] = f"PARAMETERS DIFFER (ours {params:,}, theirs {trained:,}); {row['note']}"
        if total > trained:
            row["note"] += f"; their {total - trained:,} unused parameters (no gradient) uncounted"
    return row


def _median(timings: list[Any], timing: type) -> Any:
    return timing(*(statistics.median(getattr(t, f) for t in timings) for f in ("wall", "cpu")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planners", default=",".join(PLANNERS))
    parser.add_argument("--presets", default="small")
    parser.add_argument("--steps", type=int, default=BenchConfig.steps)
    parser.add_argument("--repeat", type=int, default=BenchConfig.repeat)
    parser.add_argument("--peer", default="", help="Folder holding the peers' checkouts.")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    config = BenchConfig(
        tuple(args.planners.split(",")), tuple(args.presets.split(",")), args.steps,
        args.repeat, args.peer, args.device,
    )  # fmt: skip
    run_bench(config)


if __name__ == "__main__":
    main()
