"""Every setting of a training run, as frozen dataclasses, with presets and overrides.

A run's config is built in one way: a preset (``tiny``, ``small``, ``paper`` and one per peer,
``pdpp``, ``kepp``, ...: sizes), the method (the planner, ``clad.planners``), then an optional
TOML file, then ``--set section.field=value`` overrides, each checked against the field's type. A
preset names the method it is for (a peer's preset: that peer; the others: CLAD), used when no
method is given. Sizes that depend on the data (C, A, O, Dt) are not here: they come from the
store (:class:`DataDims`). The config travels into every artifact (``config.json``, checkpoints).
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal


class ConfigError(ValueError):
    """A config file or override names an unknown field or gives a value of the wrong type
    or out of its range (the message names the field)."""


VAEInputs = Literal["both", "visual", "language"]
Sampler = Literal["ddpm", "ddim"]
# DDIM timesteps: "trailing" from N-1 (199, 179, ..., 19); "uniform", the peers' (180, ..., 20, 0)
DdimSpacing = Literal["trailing", "uniform"]
# checkpoint selection: a carved validation split; the peers' (best test SR every eval_every
# steps, which reads the test split while training); or the last weights
Select = Literal["val", "test-peer", "last"]
SELECTS: tuple[str, ...] = typing.get_args(Select)
Device = Literal["auto", "cpu", "cuda"]
DEVICES: tuple[str, ...] = typing.get_args(Device)
NoiseMode = Literal["multi_add", "single_add"]  # clad.planners.actiondiffusion.noise
NoisePlacement = Literal["subsample", "slice"]


@dataclass(frozen=True)
class UNetConfig:
    dim: int = 512  # width of the first level
    dim_mults: tuple[int, ...] = (1, 2, 4)  # width multiplier per level; mid = dim * last
    kernel_size: int = 3  # temporal conv of the residual blocks
    updown_kernel: int = 1  # 1: length stays T (paper); 2: PDPP's T -> T-1 per level
    n_groups: int = 32  # GroupNorm groups
    zero_final: bool = False  # zero-initialise the final conv block's conv (the peers' code does)

    def __post_init__(self) -> None:
        _at_least(self, 1, "dim", "kernel_size", "n_groups")
        _require(len(self.dim_mults) > 0, "dim_mults", "needs at least one level")
        _require(all(m >= 1 for m in self.dim_mults), "dim_mults", "must all be >= 1")
        _require(self.updown_kernel in (1, 2), "updown_kernel", "must be 1 or 2")
        for width in (self.dim * m for m in self.dim_mults):
            _require(width % self.n_groups == 0, "n_groups", f"must divide width {width}")

    @property
    def mid_dim(self) -> int:
        return self.dim * self.dim_mults[-1]


@dataclass(frozen=True)
class VAEConfig:
    inputs: VAEInputs = "both"  # what x_s, x_g hold: o ⊕ N (both), o only, N only
    hidden: int = 512  # one hidden layer in the encoder and in the decoder
    latent: int = 128
    kl_weight: float = 1.0
    # z_s, z_g when sampling a plan: the posterior mean, or a draw (the paper's Eq. 6)
    test_latent: Literal["mean", "sample"] = "mean"

    def __post_init__(self) -> None:
        _at_least(self, 1, "hidden", "latent")
        _at_least(self, 0, "kl_weight")


@dataclass(frozen=True)
class ClassifierConfig:
    hidden: int = 0  # first layer width; 0: O // 3 (PDPP's head)
    wide: int = 0  # middle layer width; 0: 4 * O

    def __post_init__(self) -> None:
        _at_least(self, 0, "hidden", "wide")


@dataclass(frozen=True)
class DiffusionConfig:
    n_steps: int = 200  # N (use 50 for NIV)
    cosine_s: float = 0.008
    end_action_weight: float = 10.0  # loss weight of the first and last rows' action entries
    sampler: Sampler = "ddim"  # used for validation
    sample_steps: int = 10  # DDIM steps (DDPM always takes all N)
    ddim_spacing: DdimSpacing = "trailing"  # which timesteps DDIM visits

    def __post_init__(self) -> None:
        _at_least(self, 1, "n_steps", "sample_steps")
        _at_least(self, 0, "end_action_weight", "cosine_s")
        n, k = self.n_steps, self.sample_steps
        _require(k <= n, "sample_steps", f"must be <= n_steps ({n}), got {k}")


@dataclass(frozen=True)
class SchemaConfig:
    """SCHEMA's networks (``clad.planners.schema.net``), at its scripts' sizes for every dataset."""

    states: str = "sim"  # the store's states/<name>: the description features it reads
    d_model: int = 128  # its embed_dim
    heads: int = 32  # its attn_heads (head width 4 at d 128)
    layers: int = 2  # per decoder
    mlp_ratio: int = 2
    dropout: float = 0.2  # decoders, classifier and task head
    encoder_dropout: float = 0.4  # on the state encoder's inputs
    state_task: bool = True  # task logits in the state decoder's queries (NIV's script: false)
    state_decode_weight: float = 0.1  # of the state-decoding MSE in the total loss

    def __post_init__(self) -> None:
        _at_least(self, 1, "d_model", "heads", "layers", "mlp_ratio")
        _require(self.d_model % self.heads == 0, "heads", f"must divide d_model {self.d_model}")
        _require(self.d_model % 2 == 0, "d_model", "must be even (sinusoidal positions)")
        for name in ("dropout", "encoder_dropout"):
            value = getattr(self, name)
            _require(0 <= value < 1, name, f"must be in [0, 1), got {value!r}")
        _at_least(self, 0, "state_decode_weight")


@dataclass(frozen=True)
class KeppConfig:
    """KEPP's plan model (``clad.planners.kepp.planner``); its step model weighs its ends by
    ``diffusion.end_action_weight`` (10, PDPP's), both use ``unet`` and ``diffusion``."""

    plan_end_weight: float = 5.0  # plan model: loss weight of the first and last rows' actions

    def __post_init__(self) -> None:
        _at_least(self, 0, "plan_end_weight")


@dataclass(frozen=True)
class AttentionUNetConfig:
    """ActionDiffusion's attention U-Net (``clad.planners.actiondiffusion.net``). Its code's widths per dataset:
    512 x (1, 2, 4) for CrossTask and COIN, 256 x (1, 2, 4, 8) for NIV."""

    dim: int = 512  # width of the first level
    dim_mults: tuple[int, ...] = (1, 2, 4)  # width multiplier per level; the length never changes
    heads: int = 4  # attention heads at every level
    mid_heads: int = 16  # attention heads of the mid block
    dropout: float = 0.5  # on the residual blocks' skip input
    n_groups: int = 32  # GroupNorm groups

    def __post_init__(self) -> None:
        _at_least(self, 1, "dim", "heads", "mid_heads", "n_groups")
        _require(len(self.dim_mults) > 0, "dim_mults", "needs at least one level")
        _require(all(m >= 1 for m in self.dim_mults), "dim_mults", "must all be >= 1")
        for width in (self.dim * m for m in self.dim_mults):
            _require(width % self.n_groups == 0, "n_groups", f"must divide width {width}")
            _require(width % self.heads == 0, "heads", f"must divide width {width}")
        mid = self.dim * self.dim_mults[-1]
        _require(mid % self.mid_heads == 0, "mid_heads", f"must divide the mid width {mid}")
        _require(0 <= self.dropout < 1, "dropout", f"must be in [0, 1), got {self.dropout!r}")


@dataclass(frozen=True)
class ActionDiffusionConfig:
    """ActionDiffusion's training noise (``clad.planners.actiondiffusion.noise``); its DDIM spacing is
    ``diffusion.ddim_spacing`` ("uniform" in its code)."""

    # multi_add: row j's noise holds the running sum of the GT actions' text embeddings up to j;
    # single_add: row j's embedding alone
    noise: NoiseMode = "multi_add"
    # subsample: A random dims of each embedding fill the action block (its CrossTask and NIV;
    # single_add: a Dt-wide slice anywhere in the row); slice: a Dt-wide slice of the action
    # block at a random offset (its COIN: needs A > Dt)
    placement: NoisePlacement = "subsample"


@dataclass(frozen=True)
class ModelConfig:
    """The networks of the diffusion planners (``clad``: all of them but the attention U-Net;
    ``pdpp``: no VAE, no f; ``actiondiffusion``: the attention U-Net, classifier, diffusion)."""

    constraint_hidden: int = 2048  # hidden width of f: 2·latent -> hidden -> mid_dim
    unet: UNetConfig = field(default_factory=UNetConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    kepp: KeppConfig = field(default_factory=KeppConfig)
    schema: SchemaConfig = field(default_factory=SchemaConfig)
    attention_unet: AttentionUNetConfig = field(default_factory=AttentionUNetConfig)
    actiondiffusion: ActionDiffusionConfig = field(default_factory=ActionDiffusionConfig)

    def __post_init__(self) -> None:
        _at_least(self, 1, "constraint_hidden")


@dataclass(frozen=True)
class StageConfig:
    """Optimisation of one training stage (VAE, classifier, diffusion)."""

    steps: int = 1000
    lr: float = 5e-4
    weight_decay: float = 0.0
    warmup_steps: int = 100  # linear warm-up from warmup_start * lr
    warmup_start: float = 0.01  # lr factor at step 0 (the peers' warm-up starts from 0)
    decay_every: int = 0  # multiply lr by decay_gamma every this many steps; 0: never
    decay_gamma: float = 0.5

    def __post_init__(self) -> None:
        _at_least(self, 1, "steps")
        _at_least(self, 0, "weight_decay", "warmup_steps", "decay_every")
        _require(self.lr > 0, "lr", f"must be > 0, got {self.lr!r}")
        _require(
            0 < self.decay_gamma <= 1, "decay_gamma", f"must be in (0, 1], got {self.decay_gamma!r}"
        )
        _require(
            0 <= self.warmup_start <= 1,
            "warmup_start",
            f"must be in [0, 1], got {self.warmup_start!r}",
        )


@dataclass(frozen=True)
class EpochStageConfig:
    """A stage counted in epochs of the run's train windows, with a step decay per epochs
    (SCHEMA's AdamW + StepLR, its CrossTask script; COIN 5e-3, NIV 3e-3). Steps per epoch are
    ceil(train windows / batch_size), as its loader without drop_last has them."""

    epochs: int = 500
    lr: float = 4e-3
    weight_decay: float = 0.01  # AdamW's default: its --weight_decay never reaches the optimiser
    decay_epochs: int = 40  # its StepLR step_size
    decay_gamma: float = 0.65

    def __post_init__(self) -> None:
        _at_least(self, 1, "epochs", "decay_epochs")
        _at_least(self, 0, "weight_decay")
        _require(self.lr > 0, "lr", f"must be > 0, got {self.lr!r}")
        _require(
            0 < self.decay_gamma <= 1, "decay_gamma", f"must be in (0, 1], got {self.decay_gamma!r}"
        )

    def stage(self, steps_per_epoch: int) -> StageConfig:
        """The same schedule in optimiser steps: no warm-up, x gamma every decay_epochs."""
        return StageConfig(
            steps=self.epochs * steps_per_epoch,
            lr=self.lr,
            weight_decay=self.weight_decay,
            warmup_steps=0,
            decay_every=self.decay_epochs * steps_per_epoch,
            decay_gamma=self.decay_gamma,
        )


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 256  # global batch, split over DDP ranks
    vae: StageConfig = field(default_factory=lambda: StageConfig(steps=3000, lr=1e-3))
    classifier: StageConfig = field(default_factory=lambda: StageConfig(steps=3000, lr=1e-4))
    diffusion: StageConfig = field(
        default_factory=lambda: StageConfig(steps=24000, warmup_steps=2000, decay_every=8000)
    )
    # KEPP's step model (its plan model trains in ``diffusion``)
    step: StageConfig = field(
        default_factory=lambda: StageConfig(steps=24000, warmup_steps=2000, decay_every=8000)
    )
    schema: EpochStageConfig = field(default_factory=EpochStageConfig)  # SCHEMA's one stage
    grad_clip: float = 1.0
    ema_decay: float = 0.995
    ema_every: int = 10
    ema_start: int = 400  # before this step the EMA copies the weights
    checkpoint_every: int = 1000
    eval_every: int = 2000  # validation SR of the EMA weights; picks best.pt
    val_windows: int = 512  # validation subset sampled for model selection (0: all)
    log_every: int = 50
    seed: int = 0
    device: Device = "auto"
    amp: bool = True  # bfloat16 autocast on CUDA (ignored on CPU)
    select: Select = "val"  # which weights best.pt keeps (SELECTS); recorded in run.json
    compile: bool = False  # torch.compile the networks

    def __post_init__(self) -> None:
        _at_least(self, 1, "batch_size", "ema_every", "checkpoint_every", "eval_every", "log_every")
        _at_least(self, 0, "grad_clip", "ema_start", "val_windows")
        _require(
            0 <= self.ema_decay <= 1, "ema_decay", f"must be in [0, 1], got {self.ema_decay!r}"
        )


@dataclass(frozen=True)
class DataConfig:
    store: str = "features.zarr"
    dataset: str = ""
    setting: Literal["pdpp", "kepp", "fmb"] = "kepp"  # schemas.layout.SETTINGS
    horizon: int = 3
    # "carve": validation = a seeded fraction of the train videos (the store's own "val" videos,
    # such as the annotated videos in no PDPP list, are then used by nothing);
    # "store": the store's "val" split (carving only when it is empty)
    val_source: Literal["carve", "store"] = "carve"
    val_fraction: float = 0.1  # of the train videos, when carving
    val_seed: int = 0
    memory_limit_bytes: int = 0  # 0: the reader's default
    # train on windows whose upstream stages changed since they were built (validate: stale)
    allow_stale: bool = False

    def __post_init__(self) -> None:
        _require(0.0 < self.val_fraction < 1.0, "val_fraction", "must be in (0, 1)")
        _at_least(self, 1, "horizon")
        _at_least(self, 0, "memory_limit_bytes")
        _require(self.val_source in ("carve", "store"), "val_source", "carve or store")


@dataclass(frozen=True)
class RunConfig:
    method: str = "clad"  # the planner (clad.planners); recorded in every checkpoint
    preset: str = "paper"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    out_dir: str = ""  # the run directory; "" lets clad-train name it
    recipe: str = ""  # the recipe applied over the preset (clad.recipes); "" for none


@dataclass(frozen=True)
class SamplerSpec:
    """How a model samples: DDIM with ``steps`` steps, or DDPM over all N steps."""

    kind: Literal["ddim", "ddpm"] = "ddim"
    steps: int = 10  # DDIM steps; ignored by DDPM, which always takes all N

    @classmethod
    def parse(cls, text: str) -> SamplerSpec:
        """``"ddim:10"``, ``"ddim"`` (10 steps) or ``"ddpm"``."""
        kind, _, steps = text.strip().partition(":")
        if kind not in ("ddim", "ddpm") or (steps and not steps.isdigit()):
            raise ValueError(f"sampler {text!r}: expected ddim:STEPS or ddpm")
        if kind == "ddpm" and steps:
            raise ValueError(f"sampler {text!r}: ddpm always takes all N steps; write ddpm")
        spec = cls(kind, int(steps) if steps else 10)  # type: ignore[arg-type]
        if spec.steps < 1:
            raise ValueError(f"sampler {text!r}: needs at least one step")
        return spec

    def label(self, n_steps: int) -> str:
        """``ddim:10`` or ``ddpm:200`` (the model's N); DDIM never takes more than N steps."""
        return f"ddpm:{n_steps}" if self.kind == "ddpm" else f"ddim:{min(self.steps, n_steps)}"


@dataclass(frozen=True)
class DataDims:
    """The sizes a model takes from the store."""

    n_tasks: int  # C
    n_actions: int  # A
    obs_dim: int  # O = M * D
    text_dim: int  # Dt
    horizon: int  # T
    m_frames: int = 3  # M frames per observation (checkpoints before this field: layout's 3)
    states_dim: int = 0  # Dd of the state descriptions a planner reads (SCHEMA), 0: none


def _require(ok: bool, name: str, problem: str) -> None:
    """``name`` is the field's name in its dataclass; ``_merge`` prefixes the section."""
    if not ok:
        raise ConfigError(f"{name}: {problem}")


def _at_least(config: Any, low: int, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        _require(value >= low, name, f"must be >= {low}, got {value!r}")


def _small() -> RunConfig:
    """Trains on a CPU in minutes on the simulated default.

    Two U-Net levels instead of three: about 2.4x faster a step at T = 3, SR as good. The KL
    weight is 0.1: in a few hundred VAE steps a weight of 1 keeps the posterior near the prior,
    so the reparameterised z_s, z_g of training name the state about half the time and the
    diffusion model learns to ignore z_c (first-step accuracy then stays at what o_s gives).
    """
    stage = StageConfig(steps=600, lr=1e-3, warmup_steps=50)
    return RunConfig(
        preset="small",
        model=ModelConfig(
            constraint_hidden=256,
            unet=UNetConfig(dim=64, dim_mults=(1, 2)),
            vae=VAEConfig(hidden=256, latent=32, kl_weight=0.1),
            classifier=ClassifierConfig(hidden=128, wide=256),
            attention_unet=AttentionUNetConfig(dim=64, dim_mults=(1, 2)),
        ),
        train=TrainConfig(
            batch_size=64,
            vae=replace(stage, steps=400),
            classifier=replace(stage, steps=400),
            diffusion=replace(stage, steps=1500, decay_every=1000),
            step=replace(stage, steps=1500, decay_every=1000),
            ema_start=200,
            checkpoint_every=500,
            eval_every=500,
            val_windows=256,
        ),
    )


def _tiny() -> RunConfig:
    """A few steps in seconds, for tests."""
    stage = StageConfig(steps=4, lr=1e-3, warmup_steps=2)
    return RunConfig(
        preset="tiny",
        model=ModelConfig(
            constraint_hidden=32,
            unet=UNetConfig(dim=16, dim_mults=(1, 2), n_groups=8),
            vae=VAEConfig(hidden=32, latent=8),
            classifier=ClassifierConfig(hidden=16, wide=32),
            diffusion=DiffusionConfig(n_steps=20, sample_steps=4),
            schema=SchemaConfig(d_model=16, heads=4, layers=1),
            attention_unet=AttentionUNetConfig(dim=16, dim_mults=(1, 2), n_groups=8),
        ),
        train=TrainConfig(
            batch_size=8,
            schema=EpochStageConfig(epochs=2, decay_epochs=1),
            vae=stage,
            classifier=stage,
            diffusion=replace(stage, steps=6),
            step=stage,
            ema_every=2,
            ema_start=2,
            checkpoint_every=3,
            eval_every=3,
            val_windows=16,
            log_every=2,
        ),
    )


def _pdpp() -> RunConfig:
    """PDPP: the same diffusion without the constraint branch, at PDPP's U-Net size."""
    paper = RunConfig()
    model = replace(paper.model, unet=UNetConfig(dim=256, dim_mults=(1, 2, 4), updown_kernel=2))
    return replace(paper, method="pdpp", preset="pdpp", model=model)


def _schema() -> RunConfig:
    """SCHEMA as its scripts train it (PEERS.md section 2): AdamW lr 4e-3 (CrossTask; COIN 5e-3,
    NIV 3e-3 with model.schema.state_task = false), x0.65 every 40 epochs, 500 epochs of batch
    256, seed 3407, fp32, no gradient clipping, no EMA; validated every 500 steps."""
    paper = RunConfig()
    train = replace(paper.train, grad_clip=0.0, amp=False, seed=3407, eval_every=500)
    return replace(paper, method="schema", preset="schema", train=train)


def _kepp() -> RunConfig:
    """KEPP's CrossTask T = 4 recipe, the same for its step and plan models (their
    ``utils/args.py``): PDPP's U-Net, N = 200, lr 5e-4 warmed up from 0 over 4,000 steps then
    halved every 6,000, 24,000 steps, batch 256, EMA as PDPP, no gradient clipping."""
    paper = RunConfig()
    model = replace(paper.model, unet=UNetConfig(dim=256, dim_mults=(1, 2, 4), updown_kernel=2))
    stage = StageConfig(steps=24000, warmup_steps=4000, warmup_start=0.0, decay_every=6000)
    train = replace(paper.train, step=stage, diffusion=stage, grad_clip=0.0)
    return replace(paper, method="kepp", preset="kepp", model=model, train=train)


def _actiondiffusion() -> RunConfig:
    """ActionDiffusion as its code trains on CrossTask (PEERS.md section 2): N = 200, lr 5e-4
    over 24,000 steps (4,000 of warm-up from 0, halved every 6,000), batch 256, no gradient
    clipping, the EMA validated every 1,000 steps (its 5 epochs) with all N DDPM steps as its
    code selects its checkpoint, tested with its 10 uniform DDIM steps. COIN and NIV: their
    recipes."""
    paper = RunConfig()
    stage = StageConfig(steps=24000, lr=5e-4, warmup_steps=4000, warmup_start=0.0, decay_every=6000)
    train = replace(paper.train, diffusion=stage, grad_clip=0.0, eval_every=1000)
    diffusion = replace(paper.model.diffusion, sampler="ddpm", ddim_spacing="uniform")
    model = replace(paper.model, diffusion=diffusion)
    return replace(
        paper, method="actiondiffusion", preset="actiondiffusion", model=model, train=train
    )


PRESETS = {
    "tiny": _tiny,
    "small": _small,
    "pdpp": _pdpp,
    "kepp": _kepp,
    "schema": _schema,
    "actiondiffusion": _actiondiffusion,
    "paper": RunConfig,
}
PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)
# fields that left the config, with where their setting went (a one-line error, not "unknown")
MOVED = {"model.constraint": "the method chooses it: --method pdpp (or clad)"}


def preset(name: str, method: str | None = None) -> RunConfig:
    """The preset's sizes for ``method`` (default: the method the preset is for)."""
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown {name!r} (one of {', '.join(PRESETS)})")
    config = PRESETS[name]()
    return config if method is None else replace(config, method=method)


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-able dict of a config dataclass (tuples become lists)."""
    return dataclasses.asdict(config)


def from_dict(cls: type, data: Mapping[str, Any], where: str = "") -> Any:
    """Rebuild ``cls`` from a (possibly partial) dict; unknown keys or wrong types raise."""
    return _merge(cls(), data, where)


def merge(config: Any, data: Mapping[str, Any], where: str = "") -> Any:
    """``config`` with ``data``'s (possibly partial) tables over it, checked as a file's are;
    ``where`` prefixes every error (a file's path, ``"recipe NAME: "``)."""
    return _merge(config, data, where)


def _merge(base: Any, data: Mapping[str, Any], where: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(base)}
    hints = typing.get_type_hints(type(base))
    changes = {}
    for key, value in data.items():
        name = f"{where}{key}"
        moved = MOVED.get(name.rpartition(": ")[2])
        if key not in fields and moved:
            raise ConfigError(f"{name}: no longer a field ({moved})")
        if key not in fields:
            raise ConfigError(f"{name}: unknown field (one of {', '.join(fields)})")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{name}: expected a table, got {value!r}")
            changes[key] = _merge(current, value, f"{name}.")
        else:
            changes[key] = _coerce(value, hints[key], name)
    try:
        return replace(base, **changes)
    except ConfigError as exc:  # from this level's __post_init__: name the section
        raise ConfigError(f"{where}{exc}") from exc
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where.rstrip('.') or 'config'}: {exc}") from exc


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """Check ``value`` against a field's type hint; ints widen to floats, lists to tuples."""
    origin = typing.get_origin(hint)
    if origin is Literal:
        if value not in typing.get_args(hint):
            raise ConfigError(f"{name}: {value!r} is not one of {typing.get_args(hint)}")
        return value
    if origin in (tuple, list) or hint in (tuple, list):
        (item,) = typing.get_args(hint)[:1] or (Any,)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name}: expected a list, got {value!r}")
        return tuple(_coerce(v, item, name) for v in value)
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{name}: union-typed fields are not supported")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint is Any or (isinstance(value, hint) and not (hint is int and isinstance(value, bool))):
        return value
    raise ConfigError(f"{name}: expected {hint.__name__}, got {value!r}")


def parse_override(text: str) -> tuple[list[str], Any]:
    """``train.diffusion.steps=500`` -> (["train", "diffusion", "steps"], 500).

    The value is read as TOML (numbers, booleans, lists, quoted strings); a bare word is a string.
    """
    if "=" not in text:
        raise ConfigError(f"--set {text}: expected key=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip().split("."), value


def _nest(path: list[str], value: Any) -> dict[str, Any]:
    out: Any = value
    for key in reversed(path):
        out = {key: out}
    return out


def build_config(
    preset_name: str,
    config_file: str | Path | None = None,
    overrides: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
    method: str | None = None,
) -> RunConfig:
    """Preset (for ``method``), then the TOML file, then ``base`` (CLI options), then ``--set``."""
    config = preset(preset_name, method)
    if config_file is not None:
        path = Path(config_file)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: {exc}") from exc
        config = _merge(config, data, f"{path}: ")
    if base:
        config = _merge(config, base, "")
    for text in overrides:
        keys, value = parse_override(text)
        config = _merge(config, _nest(keys, value), "")
    return config
