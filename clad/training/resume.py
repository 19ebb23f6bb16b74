"""What a resumed run must match, and what it trims: the saved config and the metrics files.

A run directory holds one run. Started again, it resumes from ``checkpoints/last.pt`` only when
the requested config equals the saved one field by field, apart from the fields that do not change
what was computed up to the checkpoint (``RESUMABLE``: the device, the store's location; and more
steps of the stages the planner's ``Train`` options call ``extendable``). Model and data fields never differ (the weights and the splits follow them);
any other training field (seed, lr, batch size, ...) differs only with ``force``, and the
differences are then recorded in the checkpoints and ``run.json``.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clad.config import ConfigError, RunConfig, config_from_dict, to_dict
from schemas import StoreError

RESUMABLE = frozenset(
    {
        "out_dir",
        "train.device",
        "train.compile",
        "train.threads",
        "train.check_every",  # when the loss is checked finite: no weight depends on it
        "data.store",
        "data.memory_limit_bytes",
        "data.allow_stale",  # the store's staleness is checked again on every start
        # validation draws from its own generator: how often it runs changes no weight so far
        # (a CPU preset's eval_every grows with the steps an extended run asks for)
        "train.eval_every",
        "train.loggers",  # where the metrics go, not what was computed
    }
)
# never forced: the checkpoint's planner, weights and splits depend on them
FIXED = ("method", "model.", "data.")


@dataclass(frozen=True)
class Difference:
    field: str  # dotted, as in --set
    saved: Any
    requested: Any

    def __str__(self) -> str:
        return f"{self.field} ({json.dumps(self.saved)} → {json.dumps(self.requested)})"


def differences(saved: RunConfig, requested: RunConfig) -> list[Difference]:
    """The fields (outside ``RESUMABLE`` and the extendable stages' lengths) whose values
    differ, in config order."""
    old, new = _flat(to_dict(saved)), _flat(to_dict(requested))
    resumable = RESUMABLE | _extendable(requested)
    return [
        Difference(key, old.get(key), new.get(key))
        for key in dict.fromkeys([*old, *new])
        if key not in resumable and old.get(key) != new.get(key)
    ]


def _extendable(config: RunConfig) -> set[str]:
    """``train.STAGE.steps`` (``.epochs`` for a stage in epochs: SCHEMA's, the same StepLR) of
    every stage more steps may extend."""
    stages = getattr(type(config.train), "extendable", ())
    return {f"train.{s}.{n}" for s in stages for n in ("steps", "epochs")}


def _flat(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
    return out


def _listing(found: list[Difference]) -> str:
    return ", ".join(str(d) for d in found)


def check_resume(
    run_dir: Path, last: Path, trained: RunConfig, requested: RunConfig, force: bool
) -> list[str]:
    """Refuse to resume ``last`` (trained with ``trained``) as ``requested``; with ``force``,
    return the training fields that differ from the saved ``config.json``."""
    fixed = [d for d in differences(trained, requested) if d.field.startswith(FIXED)]
    if fixed:
        part = fixed[0].field.split(".")[0]
        raise StoreError(
            last,
            f"was trained with another {part} config: {_listing(fixed)}; pick another --out",
            field=part,
        )
    where, saved = _saved_config(run_dir / "config.json", last, trained)
    found = [d for d in differences(saved, requested) if not d.field.startswith(FIXED)]
    if found and not force:
        raise StoreError(
            where,
            f"differs from the requested run in {_listing(found)}; "
            "use --force-resume or another --out",
        )
    return [str(d) for d in found]


def _saved_config(path: Path, last: Path, trained: RunConfig) -> tuple[Path, RunConfig]:
    """``config.json`` when it reads as a config, else the checkpoint's own."""
    try:
        return path, config_from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, ConfigError, AttributeError):
        return last, trained


def trim_metrics(
    path: Path, progress: Mapping[str, int], validated: str | None = "diffusion"
) -> None:
    """Keep the records up to ``progress`` (the checkpoint resumed from), so the log reads as
    the uninterrupted run's: a killed run's rows past its checkpoint are logged again.
    ``metrics.jsonl`` line by line, ``metrics.csv`` (``--logger csv``) row by row.

    Validation rows count as steps of the stage that validates (``validated``: CLAD's
    diffusion); with no progress the log starts empty.
    """
    if not path.is_file():
        return
    tmp = path.with_name(f".{path.name}.tmp")
    if path.suffix == ".csv":
        _trim_csv(path, tmp, progress, validated)
    else:
        lines = path.read_text().splitlines()
        kept = [line for line in lines if _kept(_json(line), progress, validated)]
        tmp.write_text("".join(f"{line}\n" for line in kept))
    os.replace(tmp, path)


def _trim_csv(path: Path, tmp: Path, progress: Mapping[str, int], validated: str | None) -> None:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        columns = list(reader.fieldnames or [])
    kept = [row for row in rows if _kept(_csv_record(row), progress, validated)]
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(kept)


def _json(line: str) -> Any:
    try:
        return json.loads(line)
    except ValueError:  # a line cut short by the kill
        return None


def _csv_record(row: dict[str, str]) -> dict[str, Any]:
    step = row.get("step") or ""
    return {**row, "step": int(step) if step.isdigit() else None}  # a row cut short: no step


def _kept(record: Any, progress: Mapping[str, int], validated: str | None) -> bool:
    if not isinstance(record, dict) or not isinstance(record.get("step"), int):
        return False
    stage = validated if record.get("stage") == "val" else record.get("stage")
    return record["step"] <= (progress.get(stage, 0) if isinstance(stage, str) else 0)
