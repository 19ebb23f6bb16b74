"""SCHEMA as a planner: its networks' shapes, its losses on hand cases, a tiny store trained,
evaluated (with and without Viterbi), planned from, resumed; FMB refused.

The tiny store is the ``build_store`` fixture's toy store (5 actions, tasks A and B) with the
``transitions`` stage and SCHEMA-format descriptor files imported by ``clad-data states``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from builders.toy import DATASET, N_ACTIONS
from click.testing import CliRunner

from clad.commands.train import train as train_command
from clad.config import DataDims, SamplerSpec, build_config
from clad.data.windows import WindowStore
from clad.evaluation.evaluate import EvalConfig, evaluate
from clad.inference import TrainedPlanner as PlanRunner
from clad.planners.schema.loss import schema_losses, state_targets
from clad.planners.schema.net import Attention, SchemaNet, SchemaOutputs
from clad.planners.schema.options import SchemaConfig
from clad.planners.schema.planner import SchemaPlanner
from clad.planners.schema.viterbi import row_normalise
from clad.training.checkpoint import load_checkpoint
from clad.training.loop import train
from pipeline.stages.materialise import materialise_windows
from pipeline.stages.states import StatesConfig, import_states
from pipeline.stages.transitions import build_transitions
from pipeline.store import StageRecord, Store
from schemas import layout

STATE_DIM = 4  # Dd of the toy descriptions
STEPS = {"A": ["step 0", "step 2", "step 4"], "B": ["step 1", "step 3"]}  # the toy's tasks


def write_descriptors(folder: Path, seed: int = 0) -> tuple[Path, Path, np.ndarray]:
    """SCHEMA's released layout: descriptors JSON and float16 features [A, 6, Dd]."""
    entry = {"description": "d", "before": ["b0", "b1", "b2"], "after": ["a0", "a1", "a2"]}
    path = folder / "descriptors.json"
    path.write_text(
        json.dumps({task: dict.fromkeys(steps, entry) for task, steps in STEPS.items()})
    )
    rows = np.random.default_rng(seed).normal(size=(N_ACTIONS, 6, STATE_DIM)).astype(np.float16)
    np.save(folder / "features.npy", rows)
    return path, folder / "features.npy", rows.astype(np.float32)


def schema_store(tmp: Path, build_store: Callable[..., Path]) -> tuple[Path, np.ndarray]:
    root = build_store(tmp, (3,))
    store = Store(root)
    build_transitions(store, DATASET)
    descriptors, features, rows = write_descriptors(tmp)
    config = StatesConfig(DATASET, descriptors, features=features, name="toy")
    import_states(store, config)
    return root, rows


def run_config(store: Path, out: Path, *overrides: str):
    base = {"data": {"store": str(store), "dataset": DATASET, "horizon": 3},
            "out_dir": str(out), "train": {"device": "cpu"},
            "model": {"schema": {"states": "toy"}}}  # fmt: skip
    return build_config("tiny", method="schema", overrides=overrides, base=base)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, build_store) -> Iterator[tuple[Path, Path, np.ndarray]]:
    tmp = tmp_path_factory.mktemp("schema")
    store, rows = schema_store(tmp, build_store)
    train(run_config(store, tmp / "run"), report=lambda _: None)
    yield store, tmp / "run", rows


# -- the networks ---------------------------------------------------------------------------
def dims(horizon: int) -> DataDims:
    return DataDims(n_tasks=3, n_actions=7, obs_dim=3 * 10, text_dim=0, horizon=horizon,
                    m_frames=3, states_dim=STATE_DIM)  # fmt: skip


@pytest.mark.parametrize("horizon", [3, 4, 5, 6])
def test_shapes_for_every_horizon(horizon):
    config = SchemaConfig(d_model=16, heads=4)
    net = SchemaNet(config, dims(horizon))
    net.descriptions.normal_()
    obs, task = torch.randn(5, 2, 30), torch.randint(0, 3, (5,))
    for mode, given in ((net.train(), task), (net.eval(), None)):
        out = mode(obs, given)
        assert out.action_logits.shape == (5, horizon, 7)
        assert out.states.shape == (5, horizon + 1, 16)
        assert out.state_logits.shape == (5, 2, 7) and out.task_logits.shape == (5, 3)
        assert out.descriptions.shape == (7, 6, 16)


def test_paper_sizes_and_equal_layers():
    """d 128 and 32 heads (its scripts); its layers are copies of one, so start equal."""
    net = SchemaNet(SchemaConfig(), DataDims(18, 133, 3 * 512, 0, 3, 3, 768))
    layers = net.action_decoder.decoder.layers
    assert layers[0].self_attention.heads == 32
    assert torch.equal(layers[0].mlp[0].weight, layers[1].mlp[0].weight)
    assert net.encoder.visual[0].weight.shape == (1024, 512)  # 512 -> 1024 -> 128
    assert net.encoder.describe.bias is None and net.encoder.describe.weight.shape == (128, 768)
    assert math.isclose(float(net.encoder.logit_scale.detach().exp()), 1 / 0.07, rel_tol=1e-6)


def test_attention_is_multihead_attention_with_a_shared_memory():
    """Equal to ``nn.MultiheadAttention`` given the same weights and the memory per window."""
    attention = Attention(16, 4, 0.0).eval()
    reference = torch.nn.MultiheadAttention(16, 4, batch_first=True)
    reference.load_state_dict(
        {"in_proj_weight": attention.in_proj.weight, "in_proj_bias": attention.in_proj.bias,
         "out_proj.weight": attention.out_proj.weight, "out_proj.bias": attention.out_proj.bias}
    )  # fmt: skip
    query, memory = torch.randn(3, 5, 16), torch.randn(9, 16)
    want, _ = reference(query, memory.expand(3, -1, -1), memory.expand(3, -1, -1))
    assert torch.allclose(attention(query, memory), attention.norm(want), atol=1e-5)
    assert torch.allclose(attention(query, query), attention.norm(reference(query, query, query)[0]),
                          atol=1e-5)  # fmt: skip


@torch.no_grad()
def test_state_logits_are_scaled_mean_cosines():
    """Start vs an action's 3 "before" rows, end vs its 3 "after", cosines averaged."""
    net = SchemaNet(SchemaConfig(d_model=8, heads=2), dims(3)).eval()
    net.descriptions.normal_()
    obs = torch.randn(2, 2, 30)
    out = net(obs)
    vis = net.encoder.visual(obs.unflatten(2, (3, 10)).mean(2))
    desc = net.encoder.describe(net.descriptions)
    for b in range(2):
        for a in range(7):
            for side, rows in ((0, range(3)), (1, range(3, 6))):
                cos = [torch.cosine_similarity(vis[b, side], desc[a, r], 0) for r in rows]
                want = float(torch.stack(cos).mean()) / 0.07
                assert math.isclose(float(out.state_logits[b, side, a]), want, rel_tol=1e-4)


# -- the losses -------------------------------------------------------------------------------
def hand_descriptions() -> torch.Tensor:
    """[2, 6, 2]: action 0 "before" (1, 0), "after" (0, 1); action 1 twice that."""
    one = torch.tensor([[1.0, 0.0]] * 3 + [[0.0, 1.0]] * 3)
    return torch.stack([one, 2 * one])


def test_state_targets_average_after_and_next_before():
    targets = state_targets(hand_descriptions(), torch.tensor([[0, 1, 0]]))
    # state 1: after(0) = (0, 1) and before(1) = (2, 0); state 2: after(1) = (0, 2), before(0)
    assert torch.equal(targets, torch.tensor([[[1.0, 0.5], [0.5, 1.0]]]))


def test_the_four_losses_and_their_weights():
    out = SchemaOutputs(
        state_logits=torch.zeros(1, 2, 2),
        task_logits=torch.zeros(1, 3),
        states=torch.zeros(1, 4, 2, requires_grad=True),
        action_logits=torch.zeros(1, 3, 2),
        descriptions=hand_descriptions().requires_grad_(),
    )
    losses = schema_losses(out, torch.tensor([[0, 1, 0]]), torch.tensor([2]), 0.1)
    parts = losses.parts()
    assert math.isclose(float(parts["action"]), math.log(2), rel_tol=1e-6)
    assert math.isclose(float(parts["state_encode"]), math.log(2), rel_tol=1e-6)
    assert math.isclose(float(parts["task"]), math.log(3), rel_tol=1e-6)
    assert math.isclose(float(parts["state_decode"]), (1 + 0.25 + 0.25 + 1) / 4, rel_tol=1e-6)
    want = 2 * math.log(2) + math.log(3) + 0.1 * 0.625
    assert math.isclose(float(losses.total.detach()), want, rel_tol=1e-6)
    losses.total.backward()
    assert out.descriptions.grad is None or not out.descriptions.grad.any()  # targets detached


def test_sample_decodes_with_the_transitions_buffer():
    """A transition matrix that only allows a -> a + 1: Viterbi follows it, argmax need not."""
    planner = SchemaPlanner(run_config(Path("s"), Path("o")), dims(3)).eval()
    planner.net.descriptions.normal_()
    planner.transitions.copy_(torch.roll(torch.eye(7, dtype=torch.float64), 1, dims=1))
    sample = planner.sample(SimpleInputs(torch.randn(16, 2, 30)), SamplerSpec(), None)
    first = sample.actions[:, 0]
    assert torch.equal(sample.actions, torch.stack([first, (first + 1) % 7, (first + 2) % 7], 1))
    assert torch.equal(sample.variants["argmax"], sample.action_scores.argmax(-1))
    assert sample.task is not None and sample.task.shape == (16,)


class SimpleInputs:
    def __init__(self, obs: torch.Tensor):
        self.obs, self.text = obs, torch.zeros(obs.shape[0], 2, 0)


# -- a tiny store -----------------------------------------------------------------------------
def records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_tiny_store_trains_with_its_recipe(trained):
    store, run, rows = trained
    loaded = load_checkpoint(run / "checkpoints" / "last.pt")
    planner = loaded.planner
    assert isinstance(planner, SchemaPlanner) and loaded.weights == "raw"  # no EMA
    assert loaded.dims.states_dim == STATE_DIM and loaded.dims.m_frames == 3
    assert np.array_equal(planner.net.descriptions.numpy(), rows)  # the checkpoint alone
    ws = WindowStore.open(str(store), DATASET, "kepp", 3)
    assert np.array_equal(planner.transitions.numpy(), row_normalise(ws.transitions()))
    n_train = int(planner.train_windows)
    per_epoch = math.ceil(n_train / 8)  # tiny: batch 8, 2 epochs, x0.65 every epoch, lr 4e-3
    assert loaded.progress == {"schema": 2 * per_epoch}
    logged = [r for r in records(run) if r["stage"] == "schema"]
    assert {"action", "state_encode", "task", "state_decode"} <= set(logged[0])
    for r in logged:
        assert math.isclose(r["lr"], 4e-3 * 0.65 ** (r["step"] // per_epoch), rel_tol=1e-9)
    assert any(r["stage"] == "val" for r in records(run))


def test_evaluation_has_rows_with_and_without_viterbi(trained):
    _, run, _ = trained
    report = evaluate(EvalConfig(runs=(str(run),), seeds=1, device="cpu", out_dir=None),
                      report=lambda _: None)  # fmt: skip
    rows = {r.method: r for r in report.results}
    assert rows["SCHEMA"].sampler == "viterbi" and rows["SCHEMA (argmax)"].sampler == "argmax"
    for row in (rows["SCHEMA"], rows["SCHEMA (argmax)"]):
        assert row.gt_ends and row.metrics["acc_first"].mean == 100.0
        assert row.metrics["acc_last"].mean == 100.0


def test_plans_from_the_checkpoint(trained):
    _, run, _ = trained
    planner = PlanRunner.from_checkpoint(run, device="cpu")
    obs_dim = planner.loaded.dims.obs_dim
    texts = planner.loaded.meta.action_descriptions
    result = planner.plan(np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32),
                          texts[0], texts[1], seed=0)  # fmt: skip
    assert len(result.actions) == 3 and result.sampler == "viterbi"
    assert result.task is not None and result.task_name in ("A", "B")


def test_it_resumes_and_extends(trained, tmp_path):
    store, _, _ = trained
    first = train(run_config(store, tmp_path / "r"), report=lambda _: None)
    longer = run_config(store, tmp_path / "r", "train.schema.epochs=3")
    steps = train(longer, report=lambda _: None).progress["schema"]
    assert steps == first.progress["schema"] * 3 // 2
    logged = [r["step"] for r in records(tmp_path / "r") if r["stage"] == "schema"]
    assert logged == sorted(set(logged)) and logged[-1] == steps


def test_a_store_without_descriptions_is_one_line(tmp_path, build_store):
    store = build_store(tmp_path, (3,))
    build_transitions(Store(store), DATASET)
    result = CliRunner().invoke(train_command, [
        "--store", str(store), "--dataset", DATASET, "--T", "3", "--method", "schema",
        "--preset", "tiny", "--set", "model.schema.states=toy", "--device", "cpu",
        "--out", str(tmp_path / "run")])  # fmt: skip
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "states:toy" in result.output and len(result.output.strip().splitlines()) == 1


def test_fmb_is_refused_in_one_line(tmp_path, build_store):
    """FMB has no state descriptions; the paper leaves SCHEMA out of it."""
    root = build_store(tmp_path, (3,))
    store = Store(root)
    kepp = store.read_table(DATASET, layout.windows_table("kepp", 3))
    store.write_tables(DATASET, {layout.windows_table("fmb", 3): kepp})
    store.commit(DATASET, StageRecord("windows:fmb_T3", {}, {"T": 3}))
    materialise_windows(store, DATASET, "fmb", 3)
    result = CliRunner().invoke(train_command, [
        "--store", str(root), "--dataset", DATASET, "--setting", "fmb", "--T", "3",
        "--method", "schema", "--preset", "tiny", "--device", "cpu",
        "--out", str(tmp_path / "run")])  # fmt: skip
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert "FMB" in result.output and len(result.output.strip().splitlines()) == 1
