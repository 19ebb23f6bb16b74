"""clad-plan and TrainedPlanner on a tiny trained run: features in, step descriptions out."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from matplotlib.image import imsave

from clad.commands.plan import plan as plan_command
from clad.inference import EncoderSpec, StoredText, TextEmbedder, TrainedPlanner, load_features
from schemas import InputError

OBS_DIM, M, D = 24, 3, 8  # the toy store: M = 3 frames of D = 8


@pytest.fixture(scope="module")
def run(tmp_path_factory, build_store, train_tiny):
    tmp = tmp_path_factory.mktemp("plan")
    return train_tiny(build_store(tmp, (3,)), tmp / "clad_T3", 3)


@pytest.fixture()
def obs_files(tmp_path):
    rng = np.random.default_rng(0)
    start, goal = rng.normal(size=OBS_DIM).astype(np.float32), rng.normal(size=(M, D))
    np.save(tmp_path / "start.npy", start)
    np.save(tmp_path / "goal.npy", goal.astype(np.float32))
    return tmp_path / "start.npy", tmp_path / "goal.npy"


def test_python_plan_is_a_plan_of_known_actions(run, obs_files):
    planner = TrainedPlanner.from_checkpoint(run, device="cpu")
    descriptions = planner.loaded.meta.action_descriptions
    result = planner.plan(*obs_files, "step 1", "step 3", seed=1)
    assert len(result.actions) == planner.horizon == 3
    assert result.descriptions == tuple(descriptions[a] for a in result.actions)
    assert result.task_name == planner.loaded.meta.task_names[result.task]
    again = planner.plan(
        np.load(obs_files[0]), np.load(obs_files[1]).ravel(), "step 1", "step 3", seed=1
    )
    assert again == result  # arrays or files, [M, D] or [O]: the same observation


def test_known_description_takes_the_stored_embedding(run):
    planner = TrainedPlanner.from_checkpoint(run / "checkpoints" / "last.pt", device="cpu")
    stored = planner.text.stored
    assert stored.encoder == "import" and stored.embeddings.shape == (5, 6)
    np.testing.assert_array_equal(planner.text(["step 2"])[0], stored.embeddings[2])


def test_cli_text_and_json(run, obs_files):
    args = ["--run", str(run), "--start", str(obs_files[0]), "--goal", str(obs_files[1]),
            "--start-text", "step 1", "--goal-text", "step 3", "--device", "cpu"]  # fmt: skip
    result = CliRunner().invoke(plan_command, args)
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert lines[0].startswith("task: ") and len(lines) == 4 and lines[1].startswith("1. step ")
    result = CliRunner().invoke(plan_command, [*args, "--json", "--sampler", "ddpm"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert len(data["actions"]) == 3 and data["sampler"] == "ddpm:20"
    assert data["descriptions"] == [f"step {a}" for a in data["actions"]]


def test_cli_errors_name_the_input(run, obs_files, tmp_path):
    base = ["--run", str(run), "--start", str(obs_files[0]), "--goal", str(obs_files[1])]
    result = CliRunner().invoke(
        plan_command, [*base, "--start-text", "open the lid", "--goal-text", "step 3"]
    )
    assert result.exit_code == 1 and "open the lid [text]" in result.output
    assert "'import' cannot embed new text" in result.output and "Traceback" not in result.output
    np.save(tmp_path / "bad.npy", np.zeros(25, np.float32))
    bad = ["--run", str(run), "--start", str(tmp_path / "bad.npy"), "--goal", str(obs_files[1])]
    result = CliRunner().invoke(
        plan_command, [*bad, "--start-text", "step 1", "--goal-text", "step 3"]
    )
    assert result.exit_code == 1 and "bad.npy [observation]: shape (25,)" in result.output
    images = []
    for i in range(3):
        images += ["--start", str(tmp_path / f"f{i}.png")]
        imsave(tmp_path / f"f{i}.png", np.zeros((8, 8, 3)))
    pixels = ["--run", str(run), *images, "--goal", str(obs_files[1])]
    result = CliRunner().invoke(
        plan_command, [*pixels, "--start-text", "step 1", "--goal-text", "step 3"]
    )
    assert result.exit_code == 1 and "need a visual encoder" in result.output


def test_load_features_refuses_pickles(tmp_path):
    path = tmp_path / "obj.npy"
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="not a plain"):
        load_features(path, M, OBS_DIM)


@pytest.mark.slow
def test_minilm_embeds_new_text():
    pytest.importorskip("sentence_transformers")
    embedder = TextEmbedder(StoredText("minilm", np.zeros((1, 384), np.float32)), ["known"], "x")
    emb = embedder(["known", "pour the water into the glass"])
    assert emb.shape == (2, 384) and not emb[0].any() and np.linalg.norm(emb[1]) > 0.5


def test_m_frames_come_from_the_checkpoint(run):
    planner = TrainedPlanner.from_checkpoint(run, device="cpu")
    assert planner.loaded.meta.m_frames == planner.m_frames == M  # recorded from the windows
    planner.loaded.meta = replace(planner.loaded.meta, m_frames=4)  # a store with M = 4, D = 6
    frames = np.arange(OBS_DIM, dtype=np.float32)
    np.testing.assert_array_equal(planner.observation(frames.reshape(4, 6)), frames)
    with pytest.raises(InputError, match=r"expected \[24\] or \[4, 6\]"):
        planner.observation(frames.reshape(M, D))


def test_encoder_spec_reads_what_a_features_stage_records():
    described = {"name": "efficientnet-lite0", "dim": 1280, "image_size": 64, "weights": "w.pth",
                 "weights_sha256": "ab"}  # fmt: skip
    assert EncoderSpec.from_params(described) == EncoderSpec("efficientnet-lite0", 64, "ab")
    assert EncoderSpec.from_params("s3d") == EncoderSpec("s3d")
    assert EncoderSpec.from_params(None) is None and EncoderSpec.from_params({"dim": 3}) is None


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_a_gpu_is_a_one_line_error(run, obs_files):
    args = ["--run", str(run), "--start", str(obs_files[0]), "--goal", str(obs_files[1]),
            "--start-text", "step 1", "--goal-text", "step 3", "--device", "cuda"]  # fmt: skip
    result = CliRunner().invoke(plan_command, args)
    assert result.exit_code == 1
    assert result.output.strip() == "Error: --device: cuda, but no CUDA device is available"


def test_a_store_without_the_text_array_is_named(run, obs_files, tmp_path):
    args = ["--run", str(run), "--start", str(obs_files[0]), "--goal", str(obs_files[1]),
            "--start-text", "step 1", "--goal-text", "step 3",
            "--store", str(tmp_path / "x.zarr")]  # fmt: skip
    result = CliRunner().invoke(plan_command, args)
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
    assert "x.zarr/" in result.output and "no such text array" in result.output


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_observations_are_refused_naming_the_input(run, obs_files, tmp_path, bad):
    goal = np.load(obs_files[1])
    goal[1, 2] = bad
    np.save(tmp_path / "goal_bad.npy", goal)
    args = ["--run", str(run), "--start", str(obs_files[0]), "--goal", str(tmp_path / "goal_bad.npy"),
            "--start-text", "step 1", "--goal-text", "step 3", "--device", "cpu"]  # fmt: skip
    result = CliRunner().invoke(plan_command, args)
    assert result.exit_code == 1
    assert result.output == (
        f"Error: {tmp_path / 'goal_bad.npy'} [goal]: 1 of 24 values are NaN or inf (first: 10)\n"
    )
    planner = TrainedPlanner.from_checkpoint(run, device="cpu")
    with pytest.raises(InputError, match=r"array \[start\]: 1 of 24 values are NaN or inf"):
        planner.plan(goal, np.load(obs_files[0]), "step 1", "step 3")


def test_a_truncated_npy_is_one_line(run, obs_files, tmp_path):
    cut = tmp_path / "cut.npy"
    cut.write_bytes(obs_files[0].read_bytes()[:-7])
    args = ["--run", str(run), "--start", str(cut), "--goal", str(obs_files[1]),
            "--start-text", "step 1", "--goal-text", "step 3", "--device", "cpu"]  # fmt: skip
    result = CliRunner().invoke(plan_command, args)
    assert result.exit_code == 1 and len(result.output.splitlines()) == 1
    assert result.output.startswith(f"Error: {cut} [observation]: not a plain .npy/.npz array (")


def test_a_checkpoint_with_a_wrong_shape_is_one_line(run, obs_files, tmp_path):
    payload = torch.load(run / "checkpoints" / "best.pt", weights_only=True)
    payload["ema"]["model.unet.final.1.weight"] = torch.zeros(2, 2, 2)
    torch.save(payload, tmp_path / "edited.pt")
    args = ["--run", str(tmp_path / "edited.pt"), "--start", str(obs_files[0]),
            "--goal", str(obs_files[1]), "--start-text", "step 1", "--goal-text", "step 3",
            "--device", "cpu"]  # fmt: skip
    result = CliRunner().invoke(plan_command, args)
    assert result.exit_code == 1
    assert result.output.startswith(
        f"Error: {tmp_path / 'edited.pt'} [ema.model.unet.final.1.weight]: shape [2, 2, 2], the "
    )
