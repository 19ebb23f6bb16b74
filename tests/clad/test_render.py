"""Paper-ready output through the one renderer: ``clad-exp report --format md|latex|csv``
(booktabs, best in bold, ± optional; the LaTeX compiled when a TeX engine is installed), plots
as PNG with PDF and SVG twins, one colour per method, error bars cut to [0, 100]."""

from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from clad.evaluation.render import (
    Value,
    clipped_errors,
    dataset_title,
    latex_escape,
    method_colour,
    plot_sr_per_horizon,
    render_table,
)
from clad.evaluation.report import plot_confusion, summarize_plans
from clad.experiments.tables import render_tables, write_report

ROOT = Path(__file__).resolve().parents[2]
TABLES = json.loads((ROOT / "tests/data/demo_tables.json").read_text())
HEAD, RIGHT = ["method", "SR T=3", "note"], [False, True, False]
ROWS = [["CLAD", Value(41.66, 46.5), "a_b & 50%"], ["PDPP", Value(32.5, None), None]]


def test_one_table_in_three_formats():
    md = render_table(HEAD, ROWS, RIGHT, bold_best=True)
    assert md.splitlines()[2] == "| CLAD | **41.7 ± 46.5** | a_b & 50% |"
    assert "| PDPP | 32.5 | - |" in md
    latex = render_table(HEAD, ROWS, RIGHT, "latex", bold_best=True, caption="CrossTask #1")
    assert r"\toprule" in latex and r"\midrule" in latex and r"\bottomrule" in latex
    assert r"CLAD & \textbf{41.7} $\pm$ 46.5 & a\_b \& 50\% \\" in latex
    assert r"\caption{CrossTask \#1}" in latex and r"\begin{tabular}{lrl}" in latex
    plain = render_table(HEAD, ROWS, RIGHT, "latex", intervals=False)
    assert r"CLAD & 41.7 & a\_b" in plain and r"\pm" not in plain
    rows = list(csv.reader(io.StringIO(render_table(HEAD, ROWS, RIGHT, "csv"))))
    assert rows == [["method", "SR T=3", "SR T=3 ±", "note"], ["CLAD", "41.66", "46.5", "a_b & 50%"],
                    ["PDPP", "32.5", "", ""]]  # fmt: skip
    with pytest.raises(ValueError, match="format 'html'"):
        render_table(HEAD, ROWS, RIGHT, "html")  # type: ignore[arg-type]


def test_the_experiment_tables_in_latex(tmp_path):
    latex = render_tables(TABLES, fmt="latex")
    assert r"\caption{Table I: CrossTask (simulated)}" in latex
    rows = TABLES["tables"][0]["rows"]
    clad = next(row for row in rows if row["method"] == "CLAD")
    sr, macc = clad["values"]["3"]["sr"], clad["values"]["3"]["macc"]  # the demo's, as it ran
    best = sr["mean"] == max(row["values"]["3"]["sr"]["mean"] for row in rows)
    mean = f"\\textbf{{{sr['mean']:.1f}}}" if best else f"{sr['mean']:.1f}"
    row = f"CLAD & no & val & {mean} $\\pm$ {sr['half_width']:.1f} & {macc['mean']:.1f} $\\pm$"
    assert row in latex
    assert latex.count(r"\begin{table}") == len(TABLES["tables"])
    assert render_tables(TABLES) == render_tables(TABLES, fmt="md")  # the README's, unchanged
    engine = next((e for e in ("pdflatex", "lualatex", "xelatex") if shutil.which(e)), None)
    if engine is None:
        pytest.skip("no TeX engine installed: the table's text is checked above")
    (tmp_path / "t.tex").write_text(
        "\\documentclass{article}\n\\usepackage{booktabs}\n\\usepackage[margin=1cm,landscape]"
        f"{{geometry}}\n\\begin{{document}}\n{latex}\n\\end{{document}}\n"
    )
    done = subprocess.run([engine, "-interaction=nonstopmode", "-halt-on-error", "t.tex"],
                          cwd=tmp_path, capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:]


def test_plots_are_paper_ready(tmp_path):
    written = write_report(TABLES, tmp_path)
    assert {p.suffix for p in written if p.parent.name == "plots"} == {".png", ".pdf", ".svg"}
    assert (tmp_path / "tables.tex").read_text() == render_tables(TABLES, fmt="latex")
    assert method_colour("PDPP") == method_colour("PDPP (GT ends)") != method_colour("CLAD")
    assert method_colour("my planner") == method_colour("my planner")  # stable, not by order
    assert method_colour("SCHEMA (argmax)") == method_colour("SCHEMA")
    assert clipped_errors([2.5, 98.0], [46.5, 10.0]) == [[2.5, 10.0], [46.5, 2.0]]
    assert dataset_title("crosstask", simulated=True) == "CrossTask (simulated)"
    paths = plot_sr_per_horizon({"CLAD": [(3, 1.0, 30.0)], "PDPP (GT ends)": [(3, 5.0, None)]},
                                [3], "t", tmp_path / "sr.png")  # fmt: skip
    assert [p.suffix for p in paths] == [".png", ".pdf", ".svg"] and all(
        p.stat().st_size for p in paths
    )
    assert latex_escape("50% of a_1 ± 2") == r"50\% of a\_1 $\pm$ 2"


def test_confusion_of_the_middle_steps_names_the_actions(tmp_path):
    gt = np.array([[0, 1, 2, 3], [0, 2, 1, 3], [4, 1, 1, 0]])
    pred = gt.copy()
    pred[0, 1] = 2
    result = summarize_plans("PDPP", {0: pred}, gt, np.zeros(3, int), (1, 5), 8, gt_ends=True,
                             sampler="-")  # fmt: skip
    assert result.confusion_middle is not None and result.confusion_middle.sum() == 3 * 2
    assert result.confusion_middle[1, 2] == 1  # gt action 1 predicted as 2, a middle step
    names = ("crack egg", "whisk", "pour", "fry", "serve")
    paths = plot_confusion(result, tmp_path / "c.png", names)
    svg = paths[-1].read_text()
    assert "whisk" in svg and "pour" in svg and "serve" not in svg  # only middle-step actions
