"""A checkpoint alone rebuilds the model: same outputs on a fixed batch, same store facts."""

from __future__ import annotations

import pytest
import torch

from clad.checkpoint import RunMeta, build_modules, load_checkpoint, save_checkpoint
from clad.config import DataDims, build_config
from clad.train_parts import EMA
from schemas import StoreError

DIMS = DataDims(n_tasks=3, n_actions=7, obs_dim=12, text_dim=6, horizon=4)


def _meta() -> RunMeta:
    norm = {"obs_min": [-1.0] * 12, "obs_max": [1.0] * 12, "text_min": [0.0] * 6,
            "text_max": [2.0] * 6}  # fmt: skip
    return RunMeta("toy", "kepp", 4, "1.0", "d1g357", "import", tuple("abcdefg"),
                   ("x", "y", "z"), norm)  # fmt: skip


def _batch():
    g = torch.Generator().manual_seed(0)
    return torch.randn(5, 2, 12, generator=g), torch.randn(5, 2, 6, generator=g)


@pytest.mark.parametrize("preset", ["tiny", "pdpp"])
def test_round_trip_gives_identical_outputs(tmp_path, preset):
    config = build_config(preset, overrides=["model.unet.n_groups=8", "model.unet.dim=16"])
    torch.manual_seed(0)
    model, classifier = build_modules(config, DIMS)
    if model.vae is not None:
        model.vae.set_normalization(_meta().normalization())
    ema = EMA(model, 0.5, 1, 0)
    for p in model.parameters():  # make the EMA differ from the raw weights
        p.data.add_(0.01)
    path = save_checkpoint(tmp_path / "c" / "last.pt", config=config, dims=DIMS, meta=_meta(),
                           model=model, classifier=classifier, progress={"diffusion": 3},
                           ema=ema.model)  # fmt: skip
    loaded = load_checkpoint(path)
    assert loaded.config == config and loaded.dims == DIMS and loaded.meta == _meta()
    assert loaded.weights == "ema" and loaded.progress == {"diffusion": 3}
    assert loaded.meta.action_descriptions[2] == "c" and loaded.meta.task_names == ("x", "y", "z")
    obs, text = _batch()
    task = classifier.eval().predict(obs)
    assert torch.equal(loaded.classifier.predict(obs), task)

    def plan(net):
        return net.sample(obs, text, task, generator=torch.Generator().manual_seed(1))

    ema.model.eval()
    assert torch.equal(plan(loaded.model).action_scores, plan(ema.model).action_scores)
    raw = load_checkpoint(path, weights="raw")
    assert torch.equal(plan(raw.model).action_scores, plan(model.eval()).action_scores)
    if preset == "tiny":  # the VAE's scaling travels in the weights
        torch.testing.assert_close(
            loaded.vae.scale, torch.cat([torch.full((12,), 0.5), torch.full((6,), 0.5)])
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
    model, classifier = build_modules(config, DIMS)
    return save_checkpoint(tmp_path / "last.pt", config=config, dims=DIMS, meta=_meta(),
                           model=model, classifier=classifier, progress={"vae": 1})  # fmt: skip


def _edited(tmp_path, edit) -> str:
    payload = torch.load(_saved(tmp_path), weights_only=True)
    edit(payload)
    path = tmp_path / "edited.pt"
    torch.save(payload, path)
    return str(path)


def _drop_tensor(payload):
    del payload["model"]["unet.final.1.weight"]


def _reshape_tensor(payload):
    payload["classifier"]["body.0.weight"] = torch.zeros(3, 3)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_drop_tensor, r"edited.pt \[model.unet.final.1.weight\]: missing tensor"),
        (
            _reshape_tensor,
            r"edited.pt \[classifier.body.0.weight\]: shape \[3, 3\], the run's "
            r"config builds \[16, 12\]",
        ),
        (
            lambda p: p["model"].update(extra=torch.zeros(1)),
            r"edited.pt \[model.extra\]: a tensor the run's config does not build",
        ),
        (lambda p: p.pop("classifier"), r"edited.pt \[classifier\]: missing from the checkpoint"),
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
