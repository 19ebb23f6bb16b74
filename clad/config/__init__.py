"""Every setting of a training run, as frozen dataclasses, built in one way (:mod:`.build`).

- :mod:`.run`: the run config (data, the loop's settings, the planner's options), ``DataDims``;
- :mod:`.sections`: the sections planners share (U-Net, classifier, diffusion, a stage);
- :mod:`.presets`: sizes only (``tiny``, ``small``, ``paper``);
- :mod:`.build`: preset -> recipe -> ``--config`` -> options -> ``--set``, with sources;
- :mod:`.fields`: checking and merging tables, ``ConfigError``.

A planner's own sections are in its folder (``clad/planners/<name>/options.py``).
"""

from clad.config.build import Resolved, build_config, config_from_dict, default_config, resolve
from clad.config.fields import ConfigError, merge, parse_override, to_dict
from clad.config.presets import CPU_PRESETS, PRESET_NAMES, PRESETS
from clad.config.run import (
    DEVICES,
    LOGGERS,
    SELECTS,
    DataConfig,
    DataDims,
    Device,
    RunConfig,
    SamplerSpec,
    Select,
    TrainConfig,
)
from clad.config.sections import (
    ClassifierConfig,
    DdimSpacing,
    DiffusionConfig,
    EpochStageConfig,
    Sampler,
    StageConfig,
    UNetConfig,
)

__all__ = [
    "CPU_PRESETS",
    "DEVICES",
    "LOGGERS",
    "PRESETS",
    "PRESET_NAMES",
    "SELECTS",
    "ClassifierConfig",
    "ConfigError",
    "DataConfig",
    "DataDims",
    "DdimSpacing",
    "Device",
    "DiffusionConfig",
    "EpochStageConfig",
    "Resolved",
    "RunConfig",
    "Sampler",
    "SamplerSpec",
    "Select",
    "StageConfig",
    "TrainConfig",
    "UNetConfig",
    "build_config",
    "config_from_dict",
    "default_config",
    "merge",
    "parse_override",
    "resolve",
    "to_dict",
]
