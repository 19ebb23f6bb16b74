"""clad-train --logger: metrics.jsonl as before, metrics.csv beside it (and trimmed on resume as
the JSONL is), the choice in config.json, a missing tracker in one line, and TensorBoard, W&B
(offline) and MLflow (a file store) runs given the config and the rows where installed."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from builders.toy import DATASET
from click.testing import CliRunner

import clad.training.loop
from clad.commands.train import train as train_command
from clad.config import ConfigError, build_config
from clad.training import loggers
from clad.training.loggers import CsvLogger, MetricsLog, read_csv
from clad.training.loop import train
from clad.training.resume import trim_metrics


@pytest.fixture(scope="module")
def store(tmp_path_factory, make_windows_store) -> str:
    return make_windows_store(tmp_path_factory.mktemp("store"))


def _config(store: str, out: Path, *overrides: str):
    base = {"data": {"store": store, "dataset": DATASET}, "out_dir": str(out)}
    return build_config("tiny", overrides=("train.device=cpu", *overrides), base=base)


def _jsonl(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_jsonl_and_csv_hold_the_same_rows_and_config_json_the_choice(store, tmp_path):
    out = tmp_path / "run"
    args = ["--store", store, "--dataset", DATASET, "--preset", "tiny", "--out", str(out),
            "--device", "cpu", "--logger", "jsonl", "--logger", "csv"]  # fmt: skip
    result = CliRunner().invoke(train_command, args)
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["loggers"] == ["jsonl", "csv"]
    records = _jsonl(out)
    assert set(records[0]) >= {"stage", "step", "time", "loss", "lr"}  # the format of before
    rows = read_csv(out / "metrics.csv")
    assert [(r["stage"], int(r["step"])) for r in rows] == [
        (r["stage"], r["step"]) for r in records
    ]
    header = next(csv.reader((out / "metrics.csv").open()))
    assert header[:5] == ["stage", "step", "time", "loss", "lr"] and "val_sr" in header
    for record, row in zip(records, rows, strict=True):
        for key, value in record.items():
            assert row[key] == str(value), key
        assert all(row[k] == "" for k in header if k not in record)  # absent: empty
    assert not (out / "tensorboard").exists()  # no longer written unless asked for


def test_the_default_is_jsonl_alone(store, tmp_path):
    config = _config(store, tmp_path / "r")
    assert config.train.loggers == ("jsonl",)
    train(config, report=lambda _: None)
    assert (tmp_path / "r" / "metrics.jsonl").is_file()
    assert not (tmp_path / "r" / "metrics.csv").exists()


def test_csv_alone_writes_no_jsonl(store, tmp_path):
    train(_config(store, tmp_path / "r", "train.loggers=['csv']"), report=lambda _: None)
    assert (tmp_path / "r" / "metrics.csv").is_file()
    assert not (tmp_path / "r" / "metrics.jsonl").exists()


class Crash(Exception):
    pass


def test_a_resumed_run_logs_each_step_once_in_both_files(store, tmp_path, monkeypatch):
    both = ("train.loggers=['jsonl', 'csv']",)
    train(_config(store, tmp_path / "whole", *both), report=lambda _: None)
    after_step = clad.training.loop._after_step

    def crash(run, stage_run, step, *args):
        logged = after_step(run, stage_run, step, *args)
        if (stage_run.stage.name, step) == ("diffusion", 5):  # step 4 logged, checkpoint at 3
            raise Crash
        return logged

    monkeypatch.setattr(clad.training.loop, "_after_step", crash)
    with pytest.raises(Crash):
        train(_config(store, tmp_path / "cut", *both), report=lambda _: None)
    monkeypatch.undo()
    train(_config(store, tmp_path / "cut", *both), report=lambda _: None)

    def steps(run: Path) -> list[tuple[str, str]]:
        return [(r["stage"], r["step"]) for r in read_csv(run / "metrics.csv")]

    assert steps(tmp_path / "cut") == steps(tmp_path / "whole")
    assert len(_jsonl(tmp_path / "cut")) == len(steps(tmp_path / "cut"))


def test_a_resume_may_change_the_loggers(store, tmp_path):
    train(_config(store, tmp_path / "r", "train.diffusion.steps=3"), report=lambda _: None)
    more = _config(store, tmp_path / "r", "train.loggers=['jsonl', 'csv']")
    assert train(more, report=lambda _: None).progress["diffusion"] == 6


def test_csv_widens_its_header_for_a_new_value_and_trims_like_the_jsonl(tmp_path):
    path = tmp_path / "metrics.csv"
    log = CsvLogger(path)
    log.write("diffusion", 2, {"loss": 1.5, "lr": 0.1}, 10.0)
    log.write("val", 2, {"val_sr": 50.0}, 11.0)
    log.write("diffusion", 4, {"loss": 1.0, "lr": 0.1}, 12.0)
    CsvLogger(path).write("diffusion", 6, {"loss": 0.5, "lr": 0.1}, 13.0)  # a resumed run
    rows = read_csv(path)
    assert [r["step"] for r in rows] == ["2", "2", "4", "6"]
    assert rows[1] == {"stage": "val", "step": "2", "time": "11.0", "loss": "", "lr": "",
                       "val_sr": "50.0"}  # fmt: skip
    trim_metrics(path, {"diffusion": 2}, "diffusion")
    assert [(r["stage"], r["step"]) for r in read_csv(path)] == [("diffusion", "2"), ("val", "2")]


def test_a_logger_name_is_checked_and_a_missing_library_is_one_line(monkeypatch, tmp_path):
    with pytest.raises(ConfigError, match=r"train.loggers: 'neptune' is not one of"):
        build_config("tiny", overrides=["train.loggers=['neptune']"])
    with pytest.raises(ConfigError, match="train.loggers: names one twice"):
        build_config("tiny", overrides=["train.loggers=['csv', 'csv']"])
    monkeypatch.setattr(loggers.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ConfigError) as error:
        loggers.check_available(("jsonl", "wandb"))
    assert str(error.value) == (
        "train.loggers: wandb needs the wandb package: pip install 'clad[track]'"
    )
    result = CliRunner().invoke(
        train_command,
        ["--store", str(tmp_path / "s.zarr"), "--dataset", "x", "--logger", "mlflow"],
    )
    assert result.exit_code == 1
    assert result.output == (
        "Error: train.loggers: mlflow needs the mlflow package: pip install 'clad[track]'\n"
    )


def test_every_logger_gets_the_flat_config_first(store, tmp_path):
    seen: list[tuple] = []

    class Recorder(loggers.Logger):
        def start(self, hparams):
            seen.append(("start", hparams))

        def write(self, stage, step, values, at):
            seen.append(("row", stage, step))

        def close(self, failed):
            seen.append(("close", failed))

    config = _config(store, tmp_path / "r", "train.diffusion.steps=2")
    with MetricsLog([Recorder()]) as log:
        for logger in log.loggers:
            logger.start(loggers.hyperparameters(config))
        log.write("diffusion", 1, {"loss": 1.0})
    (_, hparams), row, closed = seen
    assert hparams["method"] == "clad" and hparams["preset"] == "tiny"
    assert hparams["train.diffusion.steps"] == 2 and "protocol" in hparams and "recipe" in hparams
    assert row == ("row", "diffusion", 1) and closed == ("close", False)


def _run(store: str, out: Path, name: str) -> None:
    train(_config(store, out, f"train.loggers=['{name}']"), report=lambda _: None)


def test_tensorboard_gets_the_scalars_and_the_hyperparameters(store, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _run(store, tmp_path / "r", "tensorboard")
    events = EventAccumulator(str(tmp_path / "r" / "tensorboard")).Reload()
    assert {"diffusion/loss", "val/val_sr"} <= set(events.Tags()["scalars"])
    assert any("config" in tag for tag in events.Tags()["tensors"])


def test_wandb_runs_offline_in_the_run_directory(store, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    for name in ("WANDB_MODE", "WANDB_DIR", "WANDB_PROJECT"):
        monkeypatch.delenv(name, raising=False)
    _run(store, tmp_path / "r", "wandb")
    (run,) = (tmp_path / "r" / "wandb").glob("offline-run-*")
    (log,) = run.glob("*.wandb")  # W&B's record of the run, uploaded by wandb sync
    data = log.read_bytes()
    assert b"train.diffusion.steps" in data and b"diffusion/loss" in data


def test_mlflow_logs_to_a_file_store_in_the_run_directory(store, tmp_path, monkeypatch):
    pytest.importorskip("mlflow")
    from mlflow.tracking import MlflowClient

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
    _run(store, tmp_path / "r", "mlflow")
    client = MlflowClient(tracking_uri=(tmp_path / "r" / "mlruns").resolve().as_uri())
    (run,) = client.search_runs([client.get_experiment_by_name("clad").experiment_id])
    assert run.data.params["preset"] == "tiny" and run.data.params["method"] == "clad"
    assert "diffusion/loss" in run.data.metrics and run.info.status == "FINISHED"
