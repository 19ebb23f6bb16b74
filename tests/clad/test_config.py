"""Config: presets, TOML files, typed --set overrides, dict round trips."""

from __future__ import annotations

import json

import pytest

from clad.config import PRESETS, ConfigError, build_config, config_from_dict, to_dict

METHODS = ("clad", "pdpp", "actiondiffusion", "kepp", "schema")


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name, method):
    config = build_config(name, method=method)
    assert (config.preset, config.method) == (name, method)
    again = config_from_dict(json.loads(json.dumps(to_dict(config))))
    assert again == config


def test_a_saved_config_without_the_optimizer_field_ran_on_foreach_kernels():
    """The fused kernels are the default now; a run saved before the field existed used
    torch's foreach ones (bitwise its per-parameter loop) and resumes on them."""
    config = build_config("tiny")
    assert config.train.optimizer == "fused"
    saved = to_dict(config)
    del saved["train"]["optimizer"]
    assert config_from_dict(saved).train.optimizer == "foreach"
    assert config_from_dict(to_dict(config)).train.optimizer == "fused"  # named: kept


def test_presets_are_sizes_only():
    assert set(PRESETS) == {"tiny", "small", "paper"}
    assert build_config("tiny").method == "clad"
    tiny_pdpp = build_config("tiny", method="pdpp")
    assert tiny_pdpp.model.unet == build_config("tiny").model.unet  # the same sizes


def test_a_method_named_preset_is_that_method_at_the_paper_sizes():
    config = build_config("pdpp")  # pdpp-default: PDPP's CrossTask recipe, its U-Net
    assert (config.method, config.preset, config.recipe) == ("pdpp", "paper", "pdpp-default")
    assert (config.model.unet.dim, config.model.unet.updown_kernel) == (256, 2)
    assert config == build_config(None, method="pdpp")
    with pytest.raises(ConfigError, match=r"preset: 'pdpp' is a method \(--method pdpp\)"):
        build_config("pdpp", method="clad")


def test_a_planner_config_carries_only_its_own_sections():
    clad, schema = to_dict(build_config("tiny")), to_dict(build_config("tiny", method="schema"))
    assert set(clad["model"]) == {"constraint_hidden", "unet", "vae", "classifier", "diffusion"}
    assert {"vae", "classifier", "diffusion"} <= set(clad["train"]) and "schema" not in clad[
        "train"
    ]
    assert set(schema["model"]) == {"schema"} and "diffusion" not in schema["train"]
    with pytest.raises(
        ConfigError, match=r"model.schema: unknown field \(one of constraint_hidden"
    ):
        build_config("tiny", overrides=["model.schema.d_model=8"])
    with pytest.raises(ConfigError, match=r"train.vae: unknown field"):
        build_config("tiny", method="pdpp", overrides=["train.vae.steps=3"])


def test_a_saved_config_json_is_a_config_file(tmp_path):
    saved = build_config("tiny", method="kepp", overrides=["train.step.steps=7"])
    path = tmp_path / "config.json"
    path.write_text(json.dumps(to_dict(saved)))
    assert build_config("tiny", path) == saved  # its method comes from the file


def test_overrides_are_typed():
    config = build_config(
        "small",
        overrides=["train.diffusion.steps=12", "train.diffusion.lr=1", "model.vae.inputs=visual",
                   "model.unet.dim_mults=[1, 2, 4]", "train.amp=false", "data.dataset=sim"],
    )  # fmt: skip
    assert config.train.diffusion.steps == 12
    assert config.train.diffusion.lr == 1.0 and isinstance(config.train.diffusion.lr, float)
    assert config.model.vae.inputs == "visual"
    assert config.model.unet.dim_mults == (1, 2, 4)  # small has (1, 2)
    assert config.train.amp is False
    assert config.data.dataset == "sim"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("train.diffusion.stepz=3", "train.diffusion.stepz: unknown field"),
        ("train.diffusion.steps=many", "train.diffusion.steps: expected int"),
        ("model.vae.inputs=audio", "model.vae.inputs"),
        ("train.amp=1", "train.amp: expected bool"),
        ("model.unet.n_groups=7", "unet.n_groups"),
        ("data.val_fraction=1.5", "data.val_fraction"),
        ("novalue", "expected key=value"),
    ],
)
def test_bad_overrides_name_the_field(override, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        build_config("small", overrides=[override])


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("train.batch_size=0", "train.batch_size: must be >= 1, got 0"),
        ("train.log_every=0", "train.log_every: must be >= 1, got 0"),
        ("train.checkpoint_every=0", "train.checkpoint_every: must be >= 1"),
        ("train.eval_every=-3", "train.eval_every: must be >= 1, got -3"),
        ("train.ema_every=0", "train.ema_every: must be >= 1"),
        ("train.vae.steps=0", "train.vae.steps: must be >= 1, got 0"),
        ("train.diffusion.lr=0", "train.diffusion.lr: must be > 0, got 0.0"),
        ("train.classifier.warmup_steps=-1", "train.classifier.warmup_steps: must be >= 0"),
        ("train.diffusion.decay_gamma=0", "train.diffusion.decay_gamma: must be in (0, 1]"),
        ("train.ema_decay=1.5", "train.ema_decay: must be in [0, 1], got 1.5"),
        ("model.unet.n_groups=0", "model.unet.n_groups: must be >= 1, got 0"),
        ("model.unet.dim_mults=[]", "model.unet.dim_mults: needs at least one level"),
        ("model.vae.latent=0", "model.vae.latent: must be >= 1"),
        ("model.diffusion.sample_steps=500", "model.diffusion.sample_steps: must be <= n_steps"),
        ("data.horizon=0", "data.horizon: must be >= 1, got 0"),
    ],
)
def test_out_of_range_values_are_config_errors_naming_the_field(override, message):
    with pytest.raises(ConfigError) as caught:
        build_config("tiny", overrides=[override])
    assert str(caught.value).startswith(message), caught.value


def test_a_range_error_in_a_file_names_the_file_and_field(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("[train]\nlog_every = 0\n")
    with pytest.raises(ConfigError, match=r"run\.toml: train\.log_every: must be >= 1, got 0"):
        build_config("tiny", path)


def test_toml_file_then_overrides(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('method = "pdpp"\n[train]\nbatch_size = 32\n[train.classifier]\nsteps = 7\n')
    config = build_config("small", path, ["train.batch_size=16"])
    assert config.train.batch_size == 16  # --set comes last
    assert config.train.classifier.steps == 7
    assert config.train.classifier.lr == build_config("small").train.classifier.lr  # untouched
    assert config.method == "pdpp"  # the file's method types the config
    path.write_text("[train]\nbatchsize = 32\n")
    with pytest.raises(ConfigError, match="run.toml: train.batchsize: unknown field"):
        build_config("small", path)


def test_unknown_preset():
    with pytest.raises(ConfigError, match="preset: unknown 'huge'"):
        build_config("huge")
