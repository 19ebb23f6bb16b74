"""Where a run's metrics go: ``train.loggers`` (``clad-train --logger``, repeatable).

Each logger is told the run's resolved config once, when the run opens (flattened: ``method``,
``preset``, ``recipe``, ``protocol``, ``train.seed``, ...), then gets every metrics row (stage,
step, values). ``jsonl`` (``metrics.jsonl``, the default, which resume trims and tools read)
and ``csv`` (``metrics.csv``) are files of the run directory; ``tensorboard``, ``wandb`` and
``mlflow`` come with the ``track`` extra and stay offline or local (in the run directory) unless
the environment names a server. Only rank 0 logs. Details: docs/training.md#tracking.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from clad.config import ConfigError, RunConfig, to_dict
from clad.config.build import flatten
from clad.training.checkpoint import RunDir

# the optional loggers: the module each imports, and the package that provides it
LIBRARIES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
EXTRA = "pip install 'clad[track]'"

Values = Mapping[str, float]


class Logger(ABC):
    """One destination of the metrics; ``start`` and ``close`` do nothing unless it needs them."""

    def start(self, hparams: Mapping[str, Any]) -> None:  # noqa: B027 - a no-op by default
        """The run's flattened config, once, before the first row."""

    @abstractmethod
    def write(self, stage: str, step: int, values: Values, at: float) -> None:
        """One metrics row of ``stage`` at ``step`` (``at``: its wall-clock time)."""

    def close(self, failed: bool) -> None:  # noqa: B027 - a no-op by default
        """The run ended (``failed``: by an exception)."""


class JsonlLogger(Logger):
    """``metrics.jsonl``: one JSON object a row, ``{"stage", "step", "time", **values}``; the
    config is ``config.json``'s, so ``start`` adds nothing to the file."""

    def __init__(self, path: Path):
        self.path = path

    def write(self, stage: str, step: int, values: Values, at: float) -> None:
        record = {"stage": stage, "step": step, "time": at, **values}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")


class CsvLogger(Logger):
    """``metrics.csv``: columns ``stage, step, time``, then every value's name in the order first
    seen (a row without a value leaves it empty); a new name rewrites the file with a wider
    header, which happens a few times a run (the first train, validation and selection rows)."""

    def __init__(self, path: Path):
        self.path = path
        self.columns = _header(path) or ["stage", "step", "time"]

    def write(self, stage: str, step: int, values: Values, at: float) -> None:
        row = {"stage": stage, "step": step, "time": at, **values}
        new = [key for key in row if key not in self.columns]
        if new or not self.path.is_file():
            self.columns += new
            rows = read_csv(self.path)
            with open(self.path, "w", newline="") as f:
                writer = csv.DictWriter(f, self.columns)
                writer.writeheader()
                writer.writerows([*rows, row])
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.columns).writerow(row)


def _header(path: Path) -> list[str]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return next(csv.reader(f), [])


def read_csv(path: Path) -> list[dict[str, str]]:
    """``metrics.csv``'s rows as text (empty where a row has no such value); none when absent."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class TensorBoardLogger(Logger):
    """``RUN_DIR/tensorboard``: a scalar ``STAGE/NAME`` a value; the config as hyperparameters
    (the HParams tab) and as a text table."""

    def __init__(self, folder: Path):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(folder))

    def start(self, hparams: Mapping[str, Any]) -> None:
        plain = {key: _scalar(value) for key, value in hparams.items()}
        table = "\n".join(f"| {key} | {value} |" for key, value in plain.items())
        self.writer.add_text("config", "| key | value |\n|---|---|\n" + table)
        # run_name ".": beside the scalars, not in a run directory of its own
        self.writer.add_hparams(plain, {}, run_name=".")

    def write(self, stage: str, step: int, values: Values, at: float) -> None:
        for key, value in values.items():
            self.writer.add_scalar(f"{stage}/{key}", value, step, walltime=at)

    def close(self, failed: bool) -> None:
        self.writer.close()


class WandbLogger(Logger):
    """A W&B run, offline in ``RUN_DIR/wandb`` unless ``WANDB_MODE`` / ``WANDB_DIR`` say
    otherwise (``wandb sync`` uploads it later); project ``WANDB_PROJECT``, else ``clad``.
    Each stage counts its own steps from 1, so each value is plotted against ``STAGE/step``."""

    def __init__(self, run_dir: Path):
        self.run_dir, self.run, self.stages = run_dir, None, set[str]()

    def start(self, hparams: Mapping[str, Any]) -> None:
        import wandb

        options: dict[str, Any] = {"project": os.environ.get("WANDB_PROJECT", "clad")}
        if "WANDB_MODE" not in os.environ:
            options["mode"] = "offline"
        if "WANDB_DIR" not in os.environ:
            options["dir"] = str(self.run_dir)
        self.run = wandb.init(name=self.run_dir.name, config=dict(hparams), **options)

    def write(self, stage: str, step: int, values: Values, at: float) -> None:
        assert self.run is not None, "start() first"
        if stage not in self.stages:
            self.run.define_metric(f"{stage}/step")
            self.run.define_metric(f"{stage}/*", step_metric=f"{stage}/step")
            self.stages.add(stage)
        self.run.log({f"{stage}/step": step, **{f"{stage}/{k}": v for k, v in values.items()}})

    def close(self, failed: bool) -> None:
        if self.run is not None:
            self.run.finish(exit_code=1 if failed else 0)


class MlflowLogger(Logger):
    """An MLflow run in experiment ``MLFLOW_EXPERIMENT_NAME`` (else ``clad``), at
    ``MLFLOW_TRACKING_URI``, else a ``file:`` store in ``RUN_DIR/mlruns`` (``mlflow ui
    --backend-store-uri RUN_DIR/mlruns``); the config as its parameters."""

    def __init__(self, run_dir: Path):
        from mlflow.tracking import MlflowClient

        uri = os.environ.get("MLFLOW_TRACKING_URI")
        if not uri:
            uri = (run_dir / "mlruns").resolve().as_uri()
            # MLflow 3 refuses a file store unless opted in: this one is the run's own record
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        self.client, self.run_dir, self.run_id = MlflowClient(tracking_uri=uri), run_dir, ""

    def start(self, hparams: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        name = os.environ.get("MLFLOW_EXPERIMENT_NAME", "clad")
        found = self.client.get_experiment_by_name(name)
        experiment = found.experiment_id if found else self.client.create_experiment(name)
        self.run_id = self.client.create_run(experiment, run_name=self.run_dir.name).info.run_id
        params = [Param(key, str(_scalar(value))) for key, value in hparams.items()]
        self.client.log_batch(self.run_id, params=params)

    def write(self, stage: str, step: int, values: Values, at: float) -> None:
        from mlflow.entities import Metric

        stamp = int(at * 1000)
        metrics = [Metric(f"{stage}/{k}", float(v), stamp, step) for k, v in values.items()]
        self.client.log_batch(self.run_id, metrics=metrics)

    def close(self, failed: bool) -> None:
        if self.run_id:
            self.client.set_terminated(self.run_id, "FAILED" if failed else "FINISHED")


def _scalar(value: Any) -> int | float | str | bool:
    """A config value as the trackers take it: lists (``dim_mults``) and None as text."""
    return value if isinstance(value, int | float | str | bool) else json.dumps(value)


def check_available(names: Sequence[str]) -> None:
    """One line naming the extra when an optional logger's library is not installed."""
    for name in names:
        library = LIBRARIES.get(name)
        if library is not None and importlib.util.find_spec(library) is None:
            raise ConfigError(f"train.loggers: {name} needs the {library} package: {EXTRA}")


def hyperparameters(config: RunConfig) -> dict[str, Any]:
    """The run's config flattened to dotted keys (``train.diffusion.lr``), as every tracker
    takes it; ``method``, ``preset``, ``recipe`` and ``protocol`` are its top-level keys."""
    return dict(flatten(to_dict(config)))


def make_logger(name: str, files: RunDir) -> Logger:
    makers = {
        "jsonl": lambda: JsonlLogger(files.metrics),
        "csv": lambda: CsvLogger(files.metrics_csv),
        "tensorboard": lambda: TensorBoardLogger(files.tensorboard),
        "wandb": lambda: WandbLogger(files.path),
        "mlflow": lambda: MlflowLogger(files.path),
    }
    return makers[name]()


class MetricsLog:
    """Every logger of ``train.loggers`` (none off rank 0); closes them as a context manager,
    marking the run failed when an exception leaves it."""

    def __init__(self, loggers: Sequence[Logger]):
        self.loggers = list(loggers)

    @classmethod
    def open(cls, config: RunConfig, files: RunDir, enabled: bool) -> MetricsLog:
        """The run's loggers, each told its config."""
        if not enabled:
            return cls([])
        check_available(config.train.loggers)
        log = cls([make_logger(name, files) for name in config.train.loggers])
        hparams = hyperparameters(config)
        for logger in log.loggers:
            logger.start(hparams)
        return log

    def write(self, stage: str, step: int, values: dict[str, float]) -> None:
        at = round(time.time(), 3)
        for logger in self.loggers:
            logger.write(stage, step, values, at)

    def close(self, failed: bool = False) -> None:
        for logger in self.loggers:
            logger.close(failed)

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        trace: TracebackType | None,
    ) -> None:
        self.close(failed=kind is not None)
