"""A checkpoint alone rebuilds the planner: same outputs on a fixed batch, same store facts."""

from __future__ import annotations

import pytest
import torch

from clad.config import DataDims, SamplerSpec, build_config
from clad.data.meta import RunMeta
from clad.planners.base import PlanInputs
from clad.training.checkpoint import RunDir, build_planner, load_checkpoint, save_checkpoint
from clad.training.parts import EMA
from schemas import StoreError

DIMS = DataDims(n_tasks=3, n_actions=7, obs_dim=12, text_dim=6, horizon=4)


def _meta() -> RunMeta:
    norm = {"obs_min": [-1.0] * 12, "obs_max": [1.0] * 12, "text_min": [0.0] * 6,
            "text_max": [2.0] * 6}  # fmt: skip
    return RunMeta("toy", "kepp", 4, "1.0", "d1g357", "import", tuple("abcdefg"),
                   ("x", "y", "z"), norm, m_frames=3, action_text=None)  # fmt: skip


def _batch():
    g = torch.Generator().manual_seed(0)
    return torch.randn(5, 2, 12, generator=g), torch.randn(5, 2, 6, generator=g)


@pytest.mark.parametrize("preset", ["tiny", "pdpp"])
def test_round_trip_gives_identical_outputs(tmp_path, preset):
    config = build_config(preset, overrides=["model.unet.n_groups=8", "model.unet.dim=16"])
    assert config.method == ("pdpp" if preset == "pdpp" else "clad")
    torch.manual_seed(0)
    planner = build_planner(config, DIMS)
    planner.start_from_store(_meta())
    ema = EMA(planner, 0.5, 1, 0)
    for p in planner.parameters():  # make the EMA differ from the raw weights
        p.data.add_(0.01)
    path = save_checkpoint(tmp_path / "c" / "last.pt", config=config, dims=DIMS, meta=_meta(),
                           planner=planner, progress={"diffusion": 3}, ema=ema.model)  # fmt: skip
    loaded = load_checkpoint(path)
    assert loaded.config == config and loaded.dims == DIMS and loaded.meta == _meta()
    assert loaded.weights == "ema" and loaded.progress == {"diffusion": 3}
    assert type(loaded.planner) is type(planner) and loaded.planner.label == planner.label
    assert loaded.meta.action_descriptions[2] == "c" and loaded.meta.task_names == ("x", "y", "z")
    inputs = PlanInputs(*_batch())

    def plan(net):
        return net.sample(inputs, SamplerSpec("ddim", 4), torch.Generator().manual_seed(1))

    ema.model.eval()
    assert torch.equal(plan(loaded.planner).action_scores, plan(ema.model).action_scores)
    assert torch.equal(plan(loaded.planner).task, plan(ema.model).task)
    raw = load_checkpoint(path, weights="raw")
    assert torch.equal(plan(raw.planner).action_scores, plan(planner.eval()).action_scores)
    if preset == "tiny":  # the VAE's scaling travels in the weights
        torch.testing.assert_close(
            loaded.planner.model.vae.scale,
            torch.cat([torch.full((12,), 0.5), torch.full((6,), 0.5)]),
        )


def test_bad_files_are_one_line_errors(tmp_path):
    with pytest.raises(StoreError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(StoreError, match="junk.pt: not a readable checkpoint"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(1)}, other)
    with pytest.raises(StoreError, match=r"other.pt \[format\]: not a clad checkpoint"):
        load_checkpoint(other)


def _saved(tmp_path):
    config = build_config("tiny")
    return save_checkpoint(tmp_path / "last.pt", config=config, dims=DIMS, meta=_meta(),
                           planner=build_planner(config, DIMS), progress={"vae": 1})  # fmt: skip


def _edited(tmp_path, edit) -> str:
    payload = torch.load(_saved(tmp_path), weights_only=True)
    edit(payload)
    path = tmp_path / "edited.pt"
    torch.save(payload, path)
    return str(path)


def _drop_tensor(payload):
    del payload["planner"]["model.unet.final.1.weight"]


def _reshape_tensor(payload):
    payload["planner"]["classifier.body.0.weight"] = torch.zeros(3, 3)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_drop_tensor, r"edited.pt \[planner.model.unet.final.1.weight\]: missing tensor"),
        (
            _reshape_tensor,
            r"edited.pt \[planner.classifier.body.0.weight\]: shape \[3, 3\], the run's "
            r"config builds \[16, 12\]",
        ),
        (
            lambda p: p["planner"].update(extra=torch.zeros(1)),
            r"edited.pt \[planner.extra\]: a tensor the run's config does not build",
        ),
        (lambda p: p.pop("planner"), r"edited.pt \[planner\]: missing from the checkpoint"),
        (
            lambda p: p["config"].update(method="nope"),
            r"edited.pt \[config.method\]: method: unknown 'nope' \(one of clad, pdpp",
        ),
        (
            lambda p: p.update(format_version=2),
            r"edited.pt \[format_version\]: format version 2; this clad reads 4: train the run "
            r"again",
        ),
        (lambda p: p["dims"].pop("n_tasks"), r"edited.pt \[dims\]: fields do not match"),
        (lambda p: p["dims"].update(n_tasks="3"), r"edited.pt \[dims.n_tasks\]: expected a size"),
        (lambda p: p["meta"].pop("task_names"), r"edited.pt \[meta.task_names\]: expected a list"),
        (
            lambda p: p["config"]["train"].update(batch_size=0),
            r"edited.pt \[config\]: train.batch_size: must be >= 1",
        ),
        (lambda p: p.update(progress=[1]), r"edited.pt \[progress\]: expected steps per stage"),
    ],
)
def test_missing_keys_and_wrong_shapes_name_the_file_and_key(tmp_path, edit, message):
    with pytest.raises(StoreError, match=message):
        load_checkpoint(_edited(tmp_path, edit))


def test_a_truncated_checkpoint_is_one_error(tmp_path):
    path = _saved(tmp_path)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(StoreError, match=r"last.pt: not a readable checkpoint"):
        load_checkpoint(path)


def test_run_dir_names_its_files_and_finds_the_best_checkpoint(tmp_path):
    files = RunDir(tmp_path / "run")
    assert (files.config.name, files.metrics.name, files.summary.name) == (
        "config.json", "metrics.jsonl", "run.json")  # fmt: skip
    with pytest.raises(StoreError, match=r"no best.pt or last.pt: is .*run a finished"):
        files.find_checkpoint("best")
    files.checkpoints.mkdir(parents=True)
    files.last.write_bytes(b"")
    assert files.find_checkpoint("best") == files.last  # no best: the last
    files.best.write_bytes(b"")
    assert files.find_checkpoint("best") == files.best
    assert files.find_checkpoint("last") == files.last
