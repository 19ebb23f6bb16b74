"""``clad-exp compare A B``: the metric deltas of two experiments (or ``clad-eval`` reports).

A side is an experiment directory (its cells' ``result.json``, through ``experiment.json``), a
``clad-eval`` output directory or its ``report.json``. Each side is a set of rows keyed by
(dataset, method, T, metric); a method is its report label (``CLAD``, ``random (GT ends)``).
A trained row's value is the mean over training seeds of each seed's mean over sampling seeds
(as the tables give it), an untrained baseline's or a ``report.json`` row's the mean over
sampling seeds. The delta is B - A with its 95 % Welch interval (unpaired: the two sides need
not share seeds); rows on one side only are listed apart.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clad.config import ConfigError
from clad.evaluation.intervals import Difference, Interval, mean_interval, welch_difference
from clad.evaluation.metrics import METRIC_NAMES
from clad.evaluation.render import Cell, Value, format_interval, method_label, render_table
from clad.experiments.report import EXPERIMENT
from clad.experiments.tables import rows_of

Key = tuple[str, str, int, str]  # dataset, method, horizon, metric
INTERVAL = "95 % Welch interval of B - A (unpaired, unequal variances)"


@dataclass(frozen=True)
class Side:
    """One side of a comparison: its rows, and what each row's interval is over."""

    path: str
    kind: str  # "experiment" or "clad-eval report"
    rows: dict[Key, Interval]
    over: dict[Key, str]  # "training seeds" or "sampling seeds"


@dataclass(frozen=True)
class Comparison:
    a: Side
    b: Side
    shared: list[tuple[Key, Difference]]  # in A's order
    only_a: list[Key]
    only_b: list[Key]

    def to_json(self) -> dict[str, Any]:
        def row(key: Key) -> dict[str, Any]:
            return dict(zip(("dataset", "method", "horizon", "metric"), key, strict=True))

        shared = [
            {**row(key), "a": self.a.rows[key].to_json(), "b": self.b.rows[key].to_json(),
             "over_a": self.a.over[key], "over_b": self.b.over[key], "delta": d.to_json()}
            for key, d in self.shared
        ]  # fmt: skip
        return {
            "a": {"path": self.a.path, "kind": self.a.kind},
            "b": {"path": self.b.path, "kind": self.b.kind},
            "interval": INTERVAL,
            "rows": shared,
            "only_a": [row(k) for k in self.only_a],
            "only_b": [row(k) for k in self.only_b],
        }


def compare(a: str | Path, b: str | Path) -> Comparison:
    """The rows of ``a`` and ``b`` side by side, with B - A and its Welch interval."""
    left, right = load_side(Path(a)), load_side(Path(b))
    shared = [(k, welch_difference(iv, right.rows[k])) for k, iv in left.rows.items()
              if k in right.rows]  # fmt: skip
    only_a = [k for k in left.rows if k not in right.rows]
    only_b = [k for k in right.rows if k not in left.rows]
    return Comparison(left, right, shared, only_a, only_b)


def load_side(path: Path) -> Side:
    """An experiment directory, a clad-eval output directory, or a ``report.json``."""
    if (path / EXPERIMENT).is_file():
        return _experiment(path)
    report = path / "report.json" if path.is_dir() else path
    if report.is_file() and report.suffix == ".json":
        return _report(path, _read(report))
    raise ConfigError(
        f"{path}: neither an experiment directory ({EXPERIMENT}) nor a clad-eval report "
        "(report.json)"
    )


def _read(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not readable as JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object")
    return data


def _report(path: Path, report: dict[str, Any]) -> Side:
    results = report.get("results")
    if not isinstance(results, list):
        raise ConfigError(f"{path}: no results list (is it a clad-eval report.json?)")
    rows: dict[Key, Interval] = {}
    for result in results:
        method = method_label(result["method"], result["gt_ends"])
        for metric, iv in result["metrics"].items():
            rows[(report["dataset"], method, result["horizon"], metric)] = _interval(iv)
    return Side(str(path), "clad-eval report", rows, dict.fromkeys(rows, "sampling seeds"))


def _interval(iv: dict[str, Any]) -> Interval:
    """A report's interval (``Interval.to_json``) read back."""

    def value(key: str) -> float:
        return math.nan if iv.get(key) is None else float(iv[key])

    return Interval(float(iv["mean"]), value("half_width"), int(iv["n_seeds"]), value("std"))


def _experiment(path: Path) -> Side:
    """The finished cells' rows (a planner's variants and the fair protocol's ends-given
    evaluations as rows of their own), grouped over training seeds."""
    experiment = _read(path / EXPERIMENT)
    records = []
    for cell in experiment["cells"]:
        result = path / cell["dir"] / "result.json"
        if result.is_file():
            records += [r for r in rows_of(_read(result)) if r.get("state") == "done"]
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    names: dict[str, set[str]] = {}
    for r in records:
        label = method_label(r["result"]["method"], r["result"]["gt_ends"])
        names.setdefault(label, set()).add(r["name"])
        groups.setdefault((r["dataset"], f"{label}\0{r['name']}", r["horizon"]), []).append(r)
    rows: dict[Key, Interval] = {}
    over: dict[Key, str] = {}
    for (dataset, labelled, horizon), group in groups.items():
        label, name = labelled.split("\0")
        method = label if len(names[label]) == 1 else f"{label} [{name}]"  # two specs' CLADs
        for metric in group[0]["result"]["metrics"]:
            key = (dataset, method, horizon, metric)
            if group[0]["seed"] is None:  # a baseline: its own interval over sampling seeds
                rows[key], over[key] = _interval(group[0]["result"]["metrics"][metric]), "sampling"
            else:
                means = [r["result"]["metrics"][metric]["mean"] for r in group]
                rows[key], over[key] = mean_interval(means), "training"
    return Side(str(path), "experiment", rows, {k: f"{v} seeds" for k, v in over.items()})


def render_comparison(comparison: Comparison) -> str:
    """The shared rows as a Markdown table, then the rows on one side only."""
    a, b = comparison.a, comparison.b
    lines = [f"A: {a.path} ({a.kind})", f"B: {b.path} ({b.kind})", ""]
    head = ["dataset", "method", "T", "metric", "A", "B", "B - A", "interval over (A / B)"]
    rows: list[list[Cell]] = [
        [dataset, method, str(t), METRIC_NAMES.get(metric, metric),
         _cell(a.rows[key]), _cell(b.rows[key]), format_interval(d.mean, d.half_width, 2),
         a.over[key] if a.over[key] == b.over[key] else f"{a.over[key]} / {b.over[key]}"]
        for key, d in comparison.shared
        for dataset, method, t, metric in [key]
    ]  # fmt: skip
    if rows:
        right = [False, False, True, False, True, True, True, False]
        lines += [render_table(head, rows, right, digits=2), "", f"B - A: the {INTERVAL}.", ""]
    else:
        lines += ["no row is in both", ""]
    for name, keys in (("A", comparison.only_a), ("B", comparison.only_b)):
        lines += [f"only in {name}: {_listing(keys)}"] if keys else []
    return "\n".join(lines).rstrip() + "\n"


def _cell(iv: Interval) -> Value:
    return Value(iv.mean, None if math.isnan(iv.half_width) else iv.half_width)


def _listing(keys: list[Key]) -> str:
    """``crosstask CLAD T=3 (SR, mAcc, mSIoU); ...``: one entry per (dataset, method, T)."""
    grouped: dict[tuple[str, str, int], list[str]] = {}
    for dataset, method, t, metric in keys:
        grouped.setdefault((dataset, method, t), []).append(METRIC_NAMES.get(metric, metric))
    return "; ".join(f"{d} {m} T={t} ({', '.join(ms)})" for (d, m, t), ms in grouped.items())
