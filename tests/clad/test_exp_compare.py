"""clad-exp compare A B on two small experiments written as clad-exp writes them (experiment.json
and each cell's result.json) and on clad-eval reports: the shared rows with both means, B - A
and its Welch interval (pinned), the rows on one side only, --json, one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from clad.commands.exp import exp
from clad.config import ConfigError
from clad.evaluation.intervals import Interval, mean_interval, welch_difference
from clad.experiments.compare import compare

METRICS = ("sr", "macc", "msiou")


def _result(method: str, gt_ends: bool, means: dict[str, float], std: float, n: int) -> dict:
    half = 2.0 * std if n > 1 else None
    metrics = {m: {"mean": v, "half_width": half, "std": std if n > 1 else None, "n_seeds": n}
               for m, v in means.items()}  # fmt: skip
    return {"method": method, "gt_ends": gt_ends, "sampler": "ddim:10", "seeds": list(range(n)),
            "horizon": 3, "metrics": metrics}  # fmt: skip


def _experiment(out: Path, cells: list[tuple[str, str, int | None, float, bool]]) -> Path:
    """An experiment directory of done cells: (name, method label, training seed, SR, GT ends);
    mAcc is SR + 10, mSIoU SR + 20; a baseline (seed None) has 4 sampling seeds of std 2."""
    listed = []
    for name, method, seed, sr, ends in cells:
        key = f"crosstask_kepp_T3_{name}" + ("" if seed is None else f"_s{seed}")
        means = {"sr": sr, "macc": sr + 10, "msiou": sr + 20}
        result = _result(method, ends, means, 2.0, 4) if seed is None else _result(
            method, ends, means, 1.0, 2)  # fmt: skip
        record = {"key": key, "state": "done", "digest": "d", "name": name,
                  "dataset": "crosstask", "setting": "kepp", "horizon": 3, "seed": seed,
                  "select": "val", "recipe": "", "engine": [], "result": result,
                  "variants": []}  # fmt: skip
        (out / "cells" / key).mkdir(parents=True)
        (out / "cells" / key / "result.json").write_text(json.dumps(record))
        listed.append({"key": key, "dir": f"cells/{key}"})
    pending = {"key": "crosstask_kepp_T3_clad_s9", "dir": "cells/never-ran"}  # no result.json
    experiment = {"spec": "x", "simulated": True, "store": "-", "spec_digest": "-",
                  "cells": [*listed, pending]}  # fmt: skip
    (out / "experiment.json").write_text(json.dumps(experiment))
    return out


@pytest.fixture
def sides(tmp_path) -> tuple[Path, Path]:
    a = _experiment(tmp_path / "a", [
        ("clad", "CLAD", 0, 30.0, False), ("clad", "CLAD", 1, 32.0, False),
        ("random", "random", None, 5.0, True), ("kepp", "KEPP", 0, 20.0, True),
    ])  # fmt: skip
    b = _experiment(tmp_path / "b", [
        ("clad", "CLAD", 0, 40.0, False), ("clad", "CLAD", 1, 41.0, False),
        ("clad", "CLAD", 2, 45.0, False), ("random", "random", None, 6.0, True),
        ("pdpp", "PDPP", 0, 25.0, True),
    ])  # fmt: skip
    return a, b


def test_the_shared_rows_get_both_means_and_the_welch_interval_of_b_minus_a(sides):
    comparison = compare(*sides)
    shared = dict(comparison.shared)
    clad = shared[("crosstask", "CLAD", 3, "sr")]
    # A: 30, 32 (mean 31, s^2 2); B: 40, 41, 45 (mean 42, s^2 7): se^2 = 2/2 + 7/3, Welch df
    # 2.985, rounded down to 2: t = 4.3027
    se = math.sqrt(1 + 7 / 3)
    assert clad.mean == pytest.approx(11.0) and clad.df == pytest.approx(2.9851, abs=1e-4)
    assert clad.half_width == pytest.approx(4.3027 * se)
    assert comparison.a.rows[("crosstask", "CLAD", 3, "sr")].mean == 31.0
    assert comparison.b.over[("crosstask", "CLAD", 3, "macc")] == "training seeds"
    random = shared[("crosstask", "random (GT ends)", 3, "msiou")]  # its sampling seeds'
    assert random.mean == pytest.approx(1.0)  # 4 seeds of std 2 each side: df 6, t 2.4469
    assert random.half_width == pytest.approx(2.4469 * math.sqrt(2 * 4 / 4))
    assert comparison.a.over[("crosstask", "random (GT ends)", 3, "sr")] == "sampling seeds"
    assert [k[1] for k in comparison.only_a] == ["KEPP (GT ends)"] * 3
    assert [k[1] for k in comparison.only_b] == ["PDPP (GT ends)"] * 3
    assert len(shared) == 6  # CLAD and random x SR, mAcc, mSIoU; the pending cell is no row


def test_one_training_seed_has_a_delta_but_no_interval():
    one = mean_interval([30.0])
    difference = welch_difference(one, mean_interval([40.0, 41.0]))
    assert difference.mean == 10.5 and math.isnan(difference.half_width)
    assert difference.to_json()["half_width"] is None
    exact = welch_difference(Interval(1.0, 0.0, 3, 0.0), Interval(2.0, 0.0, 3, 0.0))
    assert exact.half_width == 0.0 and exact.to_json()["df"] is None  # JSON has no infinity


def test_the_command_prints_the_table_and_the_rows_of_one_side(sides):
    a, b = sides
    result = CliRunner().invoke(exp, ["compare", str(a), str(b)])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == f"A: {a} (experiment)"
    row = next(line for line in lines if line.startswith("| crosstask | CLAD | 3 | SR"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[4:] == ["31.00 ± 12.71", "42.00 ± 6.57",
                         f"11.00 ± {4.3027 * math.sqrt(1 + 7 / 3):.2f}", "training seeds"]  # fmt: skip
    assert "B - A: the 95 % Welch interval of B - A (unpaired, unequal variances)." in lines
    assert "only in A: crosstask KEPP (GT ends) T=3 (SR, mAcc, mSIoU)" in lines
    assert "only in B: crosstask PDPP (GT ends) T=3 (SR, mAcc, mSIoU)" in lines


def test_json_lists_every_row(sides):
    result = CliRunner().invoke(exp, ["compare", *map(str, sides), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["interval"].startswith("95 % Welch")
    first = data["rows"][0]
    assert (first["dataset"], first["method"], first["horizon"], first["metric"]) == (
        "crosstask", "CLAD", 3, "sr")  # fmt: skip
    assert first["a"]["mean"] == 31.0 and first["b"]["n_seeds"] == 3
    assert first["delta"]["mean"] == 11.0 and first["delta"]["ci95_low"] < 11.0
    assert {r["method"] for r in data["only_b"]} == {"PDPP (GT ends)"}


def _report(path: Path, sr: float, methods: tuple[str, ...] = ("random", "PDPP")) -> Path:
    path.mkdir(parents=True)
    results = [{**_result(m, True, {"sr": sr, "macc": sr}, 1.0, 5), "run": None,
                "n_windows": 10, "per_task_sr": []} for m in methods]  # fmt: skip
    (path / "report.json").write_text(json.dumps({"dataset": "crosstask", "results": results}))
    return path


def test_clad_eval_reports_compare_over_their_sampling_seeds(tmp_path):
    a = _report(tmp_path / "eval", 10.0)
    b = _report(tmp_path / "ddpm", 12.0, ("random",))
    comparison = compare(a, b / "report.json")  # a directory, or its report.json
    shared = dict(comparison.shared)
    delta = shared[("crosstask", "random (GT ends)", 3, "sr")]
    assert delta.mean == 2.0 and delta.half_width == pytest.approx(2.3060 * math.sqrt(2 / 5))
    assert comparison.b.kind == "clad-eval report" and len(comparison.only_a) == 2


def test_a_side_that_is_neither_is_one_line(tmp_path, sides):
    with pytest.raises(ConfigError, match="neither an experiment directory"):
        compare(tmp_path, sides[1])
    (tmp_path / "x.json").write_text("[1]")
    result = CliRunner().invoke(exp, ["compare", str(tmp_path / "x.json"), str(sides[0])])
    assert result.exit_code == 1 and result.output == (
        f"Error: {tmp_path / 'x.json'}: expected a JSON object\n"
    )
