"""Training end to end on a tiny real store: the CLI's artifacts, resume, validation carving,
DDP with two gloo processes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from builders.toy import DATASET
from click.testing import CliRunner

import clad.training.loop
from clad.commands.train import train as train_command
from clad.config import ConfigError, build_config
from clad.data.splits import carve_splits
from clad.data.windows import WindowStore
from clad.training.checkpoint import load_checkpoint
from clad.training.loop import train
from schemas import StoreError

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def store(tmp_path_factory, make_windows_store) -> str:
    return make_windows_store(tmp_path_factory.mktemp("store"))


def _config(store: str, out: Path, *overrides: str):
    base = {"data": {"store": store, "dataset": DATASET}, "out_dir": str(out)}
    return build_config("tiny", overrides=("train.device=cpu", *overrides), base=base)


def test_cli_smoke_run_writes_the_run_directory(store, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(
        train_command,
        ["--store", store, "--dataset", DATASET, "--preset", "tiny", "--out", str(out),
         "--device", "cpu", "--seed", "3"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "parameters: VAE" in result.output and "selected: best-val" in result.output
    config = json.loads((out / "config.json").read_text())
    assert config["preset"] == "tiny" and config["train"]["seed"] == 3
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records} == {"vae", "classifier", "diffusion", "val"}
    assert all(np.isfinite(r["loss"]) for r in records if "loss" in r)
    summary = json.loads((out / "run.json").read_text())
    assert summary["progress"] == {"vae": 4, "classifier": 4, "diffusion": 6}
    assert summary["splits"]["val_source"] == "carved" and summary["selected"] == "best-val"
    loaded = load_checkpoint(out / "checkpoints" / "best.pt")
    assert loaded.weights == "ema" and loaded.meta.dataset == DATASET
    assert loaded.dims.n_actions == 5 and loaded.dims.obs_dim == 24


def test_cli_errors_are_one_line(store, tmp_path):
    out = tmp_path / "run"
    args = ["--store", store, "--dataset", DATASET, "--preset", "tiny", "--out", str(out)]
    result = CliRunner().invoke(train_command, [*args, "--set", "train.vae.stepz=2"])
    assert result.exit_code == 1
    assert (
        result.output.strip() == "Error: train.vae.stepz: unknown field (one of steps, lr, "
        "weight_decay, warmup_steps, warmup_start, decay_every, decay_gamma)"
    )
    assert not out.exists()
    result = CliRunner().invoke(
        train_command,
        ["--store", str(tmp_path / "none.zarr"), "--dataset", DATASET, "--out", str(out)],
    )
    assert result.exit_code == 1 and result.output.startswith("Error: ")
    assert len(result.output.strip().splitlines()) == 1


def test_interrupted_run_resumes_to_the_same_weights(store, tmp_path):
    whole = train(_config(store, tmp_path / "whole"), report=lambda _: None)
    cut = tmp_path / "cut"
    first = train(_config(store, cut, "train.diffusion.steps=3"), report=lambda _: None)
    assert first.progress["diffusion"] == 3
    resumed = train(_config(store, cut), report=lambda _: None)
    assert resumed.progress == whole.progress
    a = load_checkpoint(whole.last_checkpoint, weights="raw")
    b = load_checkpoint(resumed.last_checkpoint, weights="raw")
    for key, value in a.raw_state.items():
        assert torch.equal(value, b.raw_state[key]), key
    for key, value in a.ema_state.items():
        assert torch.equal(value, b.ema_state[key]), key
    steps = [json.loads(line)["step"] for line in (cut / "metrics.jsonl").read_text().splitlines()
             if '"diffusion"' in line]  # fmt: skip
    assert steps == [2, 3, 4, 6]  # logged every 2 and at each stage end, never twice


def test_a_chunk_shuffled_streamed_run_resumes_to_the_in_memory_run(store, tmp_path):
    """train.shuffle_buffer: the same tensors streamed or in memory, cut and resumed or not;
    last.pt records where the data order is."""
    shuffled = ("train.shuffle_buffer=8", "train.batch_size=16")
    streamed = (*shuffled, "data.memory_limit_bytes=1")
    memory = train(_config(store, tmp_path / "memory", *shuffled), report=lambda _: None)
    cut, lines = tmp_path / "cut", []
    train(_config(store, cut, *streamed, "train.diffusion.steps=3"), report=lines.append)
    assert not any("shuffle_buffer" in line for line in lines)  # shuffled by chunks: no warning
    resumed = train(_config(store, cut, *streamed), report=lambda _: None)
    a = load_checkpoint(memory.last_checkpoint, weights="raw")
    b = load_checkpoint(resumed.last_checkpoint, weights="raw")
    for key, value in a.raw_state.items():
        assert torch.equal(value, b.raw_state[key]), key
    data = b.training["data"]
    assert data["order"] == "chunks" and data["shuffle_buffer"] == 8 and data["stream"] == 2
    epoch, batch = divmod(6, data["batches_per_epoch"])
    assert (data["epoch"], data["batch"]) == (epoch, batch)


def test_a_streamed_run_with_a_full_permutation_is_warned(store, tmp_path):
    lines: list[str] = []
    config = _config(store, tmp_path / "run", "data.memory_limit_bytes=1", "train.vae.steps=1")
    train(config, report=lines.append)
    assert any("train.shuffle_buffer=N" in line for line in lines)


def _metrics(run: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if k != "time"} for row in rows]


class Crash(Exception):
    pass


def test_a_crash_mid_stage_resumes_with_the_log_of_an_uninterrupted_run(
    store, tmp_path, monkeypatch
):
    whole = train(_config(store, tmp_path / "whole"), report=lambda _: None)
    after_step = clad.training.loop._after_step

    def crash_after_diffusion_step_5(run, stage_run, step, *args):
        logged = after_step(run, stage_run, step, *args)
        if (stage_run.stage.name, step) == ("diffusion", 5):  # step 4 logged, checkpoint at 3
            raise Crash
        return logged

    monkeypatch.setattr(clad.training.loop, "_after_step", crash_after_diffusion_step_5)
    with pytest.raises(Crash):
        train(_config(store, tmp_path / "cut"), report=lambda _: None)
    monkeypatch.undo()
    resumed = train(_config(store, tmp_path / "cut"), report=lambda _: None)
    assert _metrics(tmp_path / "cut") == _metrics(tmp_path / "whole")
    a = load_checkpoint(whole.last_checkpoint, weights="raw")
    b = load_checkpoint(resumed.last_checkpoint, weights="raw")
    for key, value in a.raw_state.items():
        assert torch.equal(value, b.raw_state[key]), key


def test_resume_refuses_another_model(store, tmp_path):
    train(_config(store, tmp_path / "r"), report=lambda _: None)
    with pytest.raises(
        StoreError,
        match=r"last.pt \[model\]: was trained with another model config: model.vae.latent "
        r"\(8 → 4\); pick another --out",
    ):
        train(_config(store, tmp_path / "r", "model.vae.latent=4"), report=lambda _: None)


def test_resume_refuses_other_training_fields_unless_forced(store, tmp_path):
    out = tmp_path / "r"
    args = ["--store", store, "--dataset", DATASET, "--preset", "tiny", "--out", str(out),
            "--device", "cpu", "--set", "train.diffusion.steps=3"]  # fmt: skip
    assert CliRunner().invoke(train_command, [*args, "--seed", "1"]).exit_code == 0
    saved = (out / "config.json").read_text()
    result = CliRunner().invoke(train_command, [*args, "--seed", "2", "--set", "train.lr=x"])
    assert result.exit_code == 1 and "train.lr: unknown field" in result.output
    result = CliRunner().invoke(train_command, [*args, "--seed", "2", "--set", "train.vae.lr=0.01"])
    assert result.exit_code == 1
    assert result.output == (
        f"Error: {out}/config.json: differs from the requested run in train.seed (1 → 2), "
        "train.vae.lr (0.001 → 0.01); use --force-resume or another --out\n"
    )
    assert (out / "config.json").read_text() == saved  # nothing rewritten
    extended = CliRunner().invoke(train_command, [*args[:-2], "--seed", "1"])  # more steps: ok
    assert extended.exit_code == 0, extended.output
    forced = CliRunner().invoke(train_command, [*args[:-2], "--seed", "2", "--force-resume"])
    assert forced.exit_code == 0, forced.output
    assert json.loads((out / "config.json").read_text())["train"]["seed"] == 2
    assert json.loads((out / "run.json").read_text())["forced_resume"] == ["train.seed (1 → 2)"]


def _stale_copy(store: str, tmp_path: Path) -> Path:
    """The store, with its features stage re-run since the windows were materialised."""
    copy = tmp_path / "stale.zarr"
    shutil.copytree(store, copy)
    manifest = copy / DATASET / "manifest.json"
    data = json.loads(manifest.read_text())
    data["stages"]["features"]["digest"] = "f" * 64
    manifest.write_text(json.dumps(data))
    return copy


def test_a_stale_store_is_refused_unless_allowed_and_then_recorded(store, tmp_path):
    stale = _stale_copy(store, tmp_path)
    out = tmp_path / "run"
    args = ["--store", str(stale), "--dataset", DATASET, "--preset", "tiny", "--out", str(out),
            "--device", "cpu"]  # fmt: skip
    built_from = json.loads((Path(store) / DATASET / "manifest.json").read_text())["stages"]
    result = CliRunner().invoke(train_command, args)
    assert result.exit_code == 1 and not out.exists()
    assert result.output == (
        f"Error: {stale}/{DATASET}/manifest.json [stages.materialise:kepp_T3.upstream.features]: "
        f"stale: stage 'materialise:kepp_T3' was built from features "
        f"{built_from['features']['digest'][:12]}, now ffffffffffff: re-run the stages "
        "clad-data validate names, or train anyway with --allow-stale\n"
    )
    result = CliRunner().invoke(train_command, [*args, "--allow-stale"])
    assert result.exit_code == 0, result.output
    assert "warning: training on a stale store" in result.output
    assert json.loads((out / "config.json").read_text())["data"]["allow_stale"] is True
    stale_links = json.loads((out / "run.json").read_text())["store"]["stale"]
    assert len(stale_links) == 1 and "now ffffffffffff" in stale_links[0]


@pytest.mark.parametrize(
    ("setting", "message"),
    [("train.batch_size=0", "train.batch_size: must be >= 1, got 0"),
     ("train.log_every=0", "train.log_every: must be >= 1, got 0")],
)  # fmt: skip
def test_out_of_range_settings_are_one_line(store, tmp_path, setting, message):
    args = ["--store", store, "--dataset", DATASET, "--preset", "tiny", "--out",
            str(tmp_path / "run"), "--device", "cpu", "--set", setting]  # fmt: skip
    result = CliRunner().invoke(train_command, args)
    assert (result.exit_code, result.output) == (1, f"Error: {message}\n")


def test_a_truncated_manifest_is_one_line(store, tmp_path):
    copy = tmp_path / "cut.zarr"
    shutil.copytree(store, copy)
    manifest = copy / DATASET / "manifest.json"
    manifest.write_text(manifest.read_text()[:100])
    args = ["--store", str(copy), "--dataset", DATASET, "--preset", "tiny", "--out",
            str(tmp_path / "run"), "--device", "cpu"]  # fmt: skip
    result = CliRunner().invoke(train_command, args)
    assert result.exit_code == 1
    assert result.output.startswith(f"Error: {manifest} [stages]: unreadable manifest (")
    assert len(result.output.splitlines()) == 1


def test_store_val_is_used_only_when_asked(tmp_path, make_windows_store):
    splits = ["train", "train", "train", "train", "val", "test"]
    url = make_windows_store(tmp_path, splits=splits, per_video=10)
    ws = WindowStore.open(url, DATASET, "kepp", 3)
    asked = carve_splits(ws, _config(url, tmp_path / "a", "data.val_source='store'").data, 0)
    assert asked.val_source == "store" and np.array_equal(asked.val, ws.split("val"))
    default = carve_splits(ws, _config(url, tmp_path / "b").data, val_windows=0)
    assert default.val_source == "carved"
    assert not set(default.val) & set(ws.split("val"))  # the store's val is left unused
    assert not set(default.train) & set(ws.split("val"))


def test_validation_is_carved_by_video_when_the_store_has_none(tmp_path, make_windows_store):
    splits = ["train", "train", "train", "train", "test", "train"]
    url = make_windows_store(tmp_path, splits=splits, per_video=10)
    ws = WindowStore.open(url, DATASET, "kepp", 3)
    config = _config(url, tmp_path / "run", "data.val_fraction=0.2")
    carved = carve_splits(ws, config.data, val_windows=0)
    videos = np.asarray(ws.video_ids())
    assert carved.val_source == "carved" and len(carved.val) == 10  # 1 of 5 videos
    assert not set(videos[carved.val]) & set(videos[carved.train])
    assert len(carved.train) + len(carved.val) == len(ws.split("train"))
    assert not set(carved.train) & set(ws.split("test"))
    again = carve_splits(ws, config.data, val_windows=0)
    assert np.array_equal(again.val, carved.val)  # seeded


@pytest.mark.slow  # three Python processes start torch: ~10 s idle, more on a busy machine
def test_ddp_with_two_gloo_processes(store, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
               "--standalone", "-m", "clad.commands.train", "--store", store,
               "--dataset", DATASET, "--preset", "tiny", "--out", str(out), "--device", "cpu"]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("run directory:") == done.stdout.count("parameters:") == 1  # rank 0
    summary = json.loads((out / "run.json").read_text())
    assert summary["world_size"] == 2
    assert summary["progress"] == {"vae": 4, "classifier": 4, "diffusion": 6}
    assert load_checkpoint(out / "checkpoints" / "last.pt").progress["diffusion"] == 6


def test_a_batch_smaller_than_the_ranks_is_a_config_error(store, tmp_path):
    from clad.data.batches import StepBatches
    from clad.training.ddp import DistContext

    ctx = DistContext(rank=0, world_size=16, local_rank=0, device=torch.device("cpu"))
    config = _config(store, tmp_path / "run")  # tiny: 8 windows a step
    with pytest.raises(ConfigError, match="train.batch_size: 8 windows a step for 16 ranks"):
        StepBatches(None, np.arange(100), config, ctx)
