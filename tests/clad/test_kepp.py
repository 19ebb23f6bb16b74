"""KEPP as a planner: its graph from a real transitions table, its path blocks, its two models at
T = 3..6, both stages trained by clad-train's library, evaluated, planned with, resumed.

The store is a small simulated CrossTask-layout world built by the real pipeline stages (ingest,
features import, text, windows, materialise, transitions).
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from clad.commands.train import train as train_command
from clad.config import DataDims, SamplerSpec, UNetConfig, build_config
from clad.data.windows import WindowStore
from clad.evaluation.evaluate import EvalConfig, evaluate
from clad.inference import TrainedPlanner as PlanRunner
from clad.planners.base import PlanInputs, TrainWindows
from clad.planners.kepp.graph import KnowledgeGraph
from clad.planners.kepp.planner import KeppPlanner, path_blocks, step_plans
from clad.training.checkpoint import load_checkpoint
from clad.training.loop import train

DATASET = "crosstask"  # the simulated release is in CrossTask's layout


def sim_store(tmp: Path) -> Path:
    """A 2-task, 24-video simulated world with T = 3 windows and its transitions table."""
    from pipeline.distributed import SchedulerConfig
    from pipeline.encoders.text.base import TextConfig
    from pipeline.simulate.crosstask import SimulateConfig, simulate
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.features_import import ImportConfig, import_features
    from pipeline.stages.ingest import run_ingest
    from pipeline.stages.materialise import materialise_windows
    from pipeline.stages.text import embed_actions
    from pipeline.stages.transitions import build_transitions
    from pipeline.stages.windows import WindowsConfig, build_windows
    from pipeline.store import Store

    sim = simulate(SimulateConfig(out=tmp / "sim", tasks=2, videos_per_task=12))
    store = Store(tmp / "store.zarr")
    run_ingest(store, IngestConfig(DATASET, sim.release_dir, str(sim.out / "split.txt")))
    sched = SchedulerConfig("threads", workers=1)
    import_features(store, ImportConfig(dataset=DATASET, source=sim.features_dir, scheduler=sched))
    embed_actions(
        store, TextConfig(DATASET, encoder="import", name="sim", embeddings=sim.text_file)
    )
    build_windows(store, WindowsConfig(DATASET, "kepp", 3))
    materialise_windows(store, DATASET, "kepp", 3, text_encoder="sim")
    build_transitions(store, DATASET)
    return tmp / "store.zarr"


def base(store: Path, out: Path) -> dict[str, Any]:
    data = {"store": str(store), "dataset": DATASET, "horizon": 3}
    return {"data": data, "out_dir": str(out), "train": {"device": "cpu"}}


@pytest.fixture(scope="module")
def kepp(tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("kepp")
    store = sim_store(tmp)
    train(build_config("tiny", method="kepp", base=base(store, tmp / "run")), report=print)
    return store, tmp / "run"


def test_the_graph_is_the_train_videos_transitions(kepp):
    store, run = kepp
    from schemas.reader import StoreReader

    reader = StoreReader(store)
    videos = reader.read_table(DATASET, "videos").to_pylist()
    train_videos = {v["video_id"] for v in videos if v["split"] == "train"}
    lists: dict[str, list[tuple[int, int]]] = {}
    for row in reader.read_table(DATASET, "steps").to_pylist():
        lists.setdefault(row["video_id"], []).append((row["order"], row["action_index"]))
    n_actions = reader.read_table(DATASET, "actions").num_rows
    counts = np.zeros((n_actions, n_actions))
    for video in train_videos:  # consecutive steps of every train video, the slow way
        steps = [a for _, a in sorted(lists[video])]
        for a, b in zip(steps[:-1], steps[1:], strict=True):
            counts[a, b] += 1
    expected = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    graph = load_checkpoint(run / "checkpoints" / "last.pt").planner.graph_weights
    np.testing.assert_allclose(graph.numpy(), expected, rtol=1e-12)
    assert counts.sum() > 0 and set(np.round(graph.sum(1).numpy(), 12)) <= {0.0, 1.0}


def test_path_blocks_assign_two_thirds_and_one_third():
    paths = torch.tensor([[[0, 1, 2], [0, 3, 2]]])  # path 1, path 2 of one window, A = 4
    block = path_blocks(paths, 4)
    assert block.shape == (1, 3, 8)
    third, two = 1 / 3, 2 / 3
    expected = [[third, 0, 0, 0], [0, two, 0, third], [0, 0, third, 0]]  # equal actions: 1/3
    torch.testing.assert_close(block[0, :, :4], torch.tensor(expected))
    torch.testing.assert_close(block[..., 4:], block[..., :4])  # the LLM block: the same paths


def hand_planner(horizon: int, n_actions: int = 6) -> KeppPlanner:
    """A planner of KEPP's U-Net kind (kernel-2 resampling, 3 levels) on a chain graph."""
    unet = UNetConfig(dim=16, dim_mults=(1, 2, 4), updown_kernel=2, n_groups=8)
    config = build_config("tiny", method="kepp", base={"model": {"unet": vars(unet)}})
    planner = KeppPlanner(config, DataDims(2, n_actions, 10, 0, horizon))
    chain = np.eye(n_actions, k=1) + np.eye(n_actions, k=-1)  # a <-> a+1
    weights = KnowledgeGraph.from_counts(*np.nonzero(chain), np.ones(int(chain.sum())), n_actions)
    planner.graph_weights.copy_(torch.from_numpy(weights.weights))
    return planner


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_shapes_and_the_step_models_zeroed_middle(horizon):
    torch.manual_seed(0)
    planner = hand_planner(horizon)
    obs, actions = torch.randn(5, 2, 10), torch.randint(0, 6, (5, horizon))
    step = planner.step_model
    condition = step.condition(obs)
    x = step.project(torch.randn(5, horizon, 6 + 10), condition)
    assert x.shape == (5, horizon, 16) and not x[:, 1:-1].any()  # actions too
    assert planner.step_model(obs, actions).loss.ndim == 0
    other = actions.clone()
    other[:, 1:-1] = (other[:, 1:-1] + 1) % 6  # the middle of the ground truth is not learnt
    torch.manual_seed(1)
    loss = planner.step_model(obs, actions).loss
    torch.manual_seed(1)
    assert torch.equal(loss, planner.step_model(obs, other).loss)
    paths = planner.retrieve(torch.tensor([[0, 2], [0, 5]]))
    assert paths.shape == (2, 2, horizon) and paths[0, 0, 0] == 0 and paths[0, 0, -1] == 2
    plan = planner.sample(PlanInputs(obs, obs[:, :, :0]), SamplerSpec("ddim", 4), None)
    assert plan.actions.shape == (5, horizon) and plan.action_scores.shape == (5, horizon, 6)
    assert planner.plan_model.layout.width == 2 * 6 + 6 + 10


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_retrieval_is_the_graphs_two_paths_for_every_pair(horizon):
    planner = hand_planner(horizon, n_actions=7)
    rng = np.random.default_rng(horizon)
    counts = rng.integers(0, 2, (7, 7)) * rng.integers(1, 5, (7, 7))
    edges = np.nonzero(counts)
    first_seen = rng.permutation(len(edges[0]))  # the order the edges were first seen
    graph = KnowledgeGraph.from_counts(*edges, counts[edges], 7, first_seen=first_seen)
    planner.graph_weights.copy_(torch.from_numpy(graph.weights))
    planner.graph_order.copy_(torch.from_numpy(graph.order))
    planner._forget_graph()
    pairs = torch.cartesian_prod(torch.arange(7), torch.arange(7))
    expected = [graph.paths(int(s), int(e), horizon) for s, e in pairs]
    assert planner.retrieve(pairs).tolist() == [[list(a), list(b)] for a, b in expected]


def test_the_train_paths_come_from_the_averaged_step_models_ends():
    planner, averaged = hand_planner(4), hand_planner(4)
    obs = torch.randn(3, 2, 10)
    batches = [
        SimpleNamespace(obs=obs[:2], index=torch.tensor([7, 2])),
        SimpleNamespace(obs=obs[2:], index=torch.tensor([4])),
    ]
    ends = iter([torch.tensor([[0, 2], [1, 1]]), torch.tensor([[3, 3]])])
    averaged.step_model.predict_ends = lambda *args: next(ends)  # type: ignore[method-assign]
    planner.step_model.predict_ends = None  # type: ignore[assignment]  # never asked
    planner._retrieve_train_paths(TrainWindows(lambda: iter(batches), averaged))
    table = planner._train_paths
    assert table is not None and table.shape == (8, 2, 4)
    expected = planner.retrieve(torch.tensor([[0, 2], [1, 1], [3, 3]]))
    assert torch.equal(table[[7, 2, 4]], expected)


def test_both_stages_train_and_a_checkpoint_alone_rebuilds_the_planner(kepp):
    _, run = kepp
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert {line.split('"stage": "')[1].split('"')[0] for line in lines} == {"step", "plan", "val"}
    loaded = load_checkpoint(run / "checkpoints" / "last.pt")
    assert isinstance(loaded.planner, KeppPlanner) and loaded.progress == {"step": 4, "plan": 6}
    assert loaded.planner.graph_weights.count_nonzero() > 0


def test_evaluated_with_the_gt_ends_that_never_reach_the_retrieval(kepp):
    store, run = kepp
    report = evaluate(EvalConfig(runs=(str(run),), seeds=2, device="cpu", out_dir=None))
    (row,) = [r for r in report.results if r.method == "KEPP"]
    assert row.gt_ends and row.sampler == "ddim:10"
    assert row.metrics["acc_first"].mean == row.metrics["acc_last"].mean == 100.0
    planner = load_checkpoint(run / "checkpoints" / "best.pt").planner
    ws = WindowStore.open(store, DATASET, "kepp", 3)
    batch = ws.get(ws.split("test")[:16])  # a Batch carries the ground truth: unused
    spec = SamplerSpec("ddim", 4)
    with_truth = planner.sample(batch, spec, torch.Generator().manual_seed(0))
    without = planner.sample(
        PlanInputs(batch.obs, batch.text), spec, torch.Generator().manual_seed(0)
    )
    assert torch.equal(with_truth.actions, without.actions)


def test_clad_plan_plans_with_it(kepp):
    _, run = kepp
    runner = PlanRunner.from_checkpoint(run, device="cpu")
    obs_dim, texts = runner.loaded.dims.obs_dim, runner.loaded.meta.action_descriptions
    start, goal = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
    result = runner.plan(start, goal, texts[0], texts[1], sampler="ddim:4", seed=0)
    assert len(result.actions) == 3 and result.task is None and result.sampler == "ddim:4"


def test_resumed_in_the_plan_stage_it_ends_where_an_unbroken_run_does(kepp, tmp_path):
    store, run = kepp
    cut = build_config(
        "tiny", method="kepp", overrides=["train.diffusion.steps=3"], base=base(store, tmp_path)
    )
    train(cut, report=lambda _: None)
    resumed = train(build_config("tiny", method="kepp", base=base(store, tmp_path)), report=print)
    assert resumed.progress == {"step": 4, "plan": 6}
    ours = load_checkpoint(tmp_path / "checkpoints" / "last.pt", weights="raw")
    theirs = load_checkpoint(run / "checkpoints" / "last.pt", weights="raw")
    for name, tensor in theirs.raw_state.items():
        assert torch.equal(ours.raw_state[name], tensor), name


def test_the_cli_trains_it_and_a_store_without_transitions_is_one_line(kepp, tmp_path, build_store):
    store, _ = kepp
    args = ["--store", str(store), "--dataset", DATASET, "--method", "kepp", "--preset", "tiny",
            "--device", "cpu", "--out", str(tmp_path / "cli")]  # fmt: skip
    result = CliRunner().invoke(train_command, args)
    assert result.exit_code == 0, result.output
    assert "knowledge graph" in result.output and "(selected: best-val)" in result.output
    bare = build_store(tmp_path / "bare", (3,))  # windows, but no transitions stage
    args = ["--store", str(bare), "--dataset", "toy", "--method", "kepp", "--preset", "tiny",
            "--device", "cpu", "--out", str(tmp_path / "bare_run")]  # fmt: skip
    result = CliRunner().invoke(train_command, args)
    assert result.exit_code == 1
    assert result.output.count("\n") == 1 and "clad-data transitions --dataset toy" in result.output


def test_the_kepp_preset_is_its_crosstask_recipe_for_both_models():
    config = build_config(None, method="kepp")
    assert config.method == "kepp" and build_config("kepp", method=None) == config
    for stage in (config.train.step, config.train.diffusion):
        assert (stage.steps, stage.lr, stage.warmup_steps, stage.decay_every) == (
            24000, 5e-4, 4000, 6000)  # fmt: skip
        assert stage.warmup_start == 0.0 and stage.decay_gamma == 0.5
    assert config.train.grad_clip == 0.0 and config.train.batch_size == 256
    unet = config.model.unet
    assert (unet.dim, unet.dim_mults, unet.updown_kernel) == (256, (1, 2, 4), 2)
    assert config.model.diffusion.n_steps == 200 and config.model.kepp.plan_end_weight == 5.0
    assert config.model.diffusion.end_action_weight == 10.0  # the step model's


def test_under_test_peer_the_step_model_is_selected_as_its_code_does(kepp, tmp_path, monkeypatch):
    """Its step stage is scored every period by its ends around zeroed middles (KEPP's
    step/main_distributed.py), and the kept weights are the step model's when its stage ends:
    here the first scoring is made the best, so the run must end with those weights."""
    from clad.training import loop

    store, _ = kepp
    kept: dict[str, torch.Tensor] = {}
    original = loop._keep_stage_best

    def first_is_best(run, sr, step):
        original(run, sr, step)
        if not kept:
            kept.update(run.state.stage_best["step"]["weights"])
            live = run.state.ema.model.step_model.state_dict()
            assert all(torch.equal(live[k], v) for k, v in kept.items())  # a copy of the EMA

    monkeypatch.setattr(loop, "_keep_stage_best", first_is_best)
    monkeypatch.setattr(loop, "_better", lambda values, best, select, ties: not best)
    sets = ["train.select=test-peer", "train.eval_every=1"]
    train(build_config("tiny", method="kepp", overrides=sets, base=base(store, tmp_path)),
          report=lambda _: None)  # fmt: skip
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    scored = [line for line in lines if line["stage"] == "step-select"]
    assert [line["step"] for line in scored] == [1, 2, 3, 4]
    plans = step_plans(load_checkpoint(tmp_path / "checkpoints" / "last.pt").planner,
                       WindowStore.open(store, DATASET, "kepp", 3).get(np.arange(4)),
                       SamplerSpec("ddim", 4), torch.Generator().manual_seed(0))  # fmt: skip
    assert (plans[:, 1:-1] == 0).all()  # its middles: the argmax of zeroed rows
    final = load_checkpoint(tmp_path / "checkpoints" / "last.pt", weights="raw")
    for name, tensor in kept.items():  # the EMA and the raw weights alike
        assert torch.equal(final.ema_state[f"step_model.{name}"], tensor), name
        assert torch.equal(final.raw_state[f"step_model.{name}"], tensor), name
