"""Drawing results, for ``clad-eval``'s report and ``clad-exp``'s tables alike: tables in
Markdown, LaTeX (booktabs) and CSV, a mean with its 95 % interval as text, a method's label and
colour, a dataset's title, and the plots (PNG with PDF and SVG twins).

The callers decide what goes in the rows (one evaluation's sampling seeds, or an experiment's
training seeds); this module only decides how a row and a plot look. A method keeps one colour
in every plot (:func:`method_colour`), so figures of one paper read together.
"""

from __future__ import annotations

import csv
import io
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

# one point of a line: (horizon T, mean SR, half-width of its 95 % interval or None)
Point = tuple[int, float, float | None]
Format = Literal["md", "latex", "csv"]
FORMATS: tuple[str, ...] = ("md", "latex", "csv")
VECTOR_FORMATS = (".pdf", ".svg")  # written beside every PNG plot, for papers
DATASET_NAMES = {"crosstask": "CrossTask", "coin": "COIN", "niv": "NIV", "fmb": "FMB"}


@dataclass(frozen=True)
class Value:
    """A table cell that is a number: a mean and the half-width of its interval (None: none)."""

    mean: float
    half_width: float | None = None


Cell = str | Value | None  # None: no value ("-")


def format_interval(mean: float, half_width: float | None, digits: int) -> str:
    """``"12.34 ± 0.56"``, or the mean alone when there is no interval (None or NaN: one seed)."""
    if half_width is None or math.isnan(half_width):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half_width:.{digits}f}"


def method_label(method: str, gt_ends: bool) -> str:
    """A plot legend's name of a row: the method, marked when it got the GT first/last actions."""
    return method + (" (GT ends)" if gt_ends else "")


def dataset_title(dataset: str, simulated: bool = False) -> str:
    """A dataset's name as its authors write it (``crosstask`` -> ``CrossTask``), marked when the
    data is simulated."""
    return DATASET_NAMES.get(dataset, dataset) + (" (simulated)" if simulated else "")


# the methods clad ships, in the order of the tables: fixed colours (matplotlib's tab10)
_KNOWN = ("CLAD", "PDPP", "ActionDiffusion", "KEPP", "SCHEMA", "random", "nearest neighbour")
_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#7f7f7f", "#8c564b",
            "#e377c2", "#bcbd22", "#17becf", "#aec7e8", "#ffbb78", "#98df8a", "#ff9896")  # fmt: skip


def method_colour(method: str) -> str:
    """One colour per method in every plot: a shipped method's own, any other's from its name
    (a stable hash, not the order it happens to be drawn in). ``SCHEMA (argmax)``,
    ``nearest neighbour (cosine)`` and ``PDPP (GT ends)`` share their method's."""
    base = method.split(" (")[0]
    if base in _KNOWN:
        return _PALETTE[_KNOWN.index(base)]
    extra = _PALETTE[len(_KNOWN) :]
    return extra[zlib.crc32(base.encode()) % len(extra)]


def table_lines(
    head: Sequence[str], rows: Sequence[Sequence[str]], right: Sequence[bool]
) -> list[str]:
    """A Markdown table: the header, the separator (``right``: right-aligned columns), the rows."""
    if not len(head) == len(right) or any(len(row) != len(head) for row in rows):
        raise ValueError(f"a table of {len(head)} columns needs as many cells in every row")
    rule = "|" + "".join("---:|" if r else "---|" for r in right)
    return [_row(head), rule, *(_row(row) for row in rows)]


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def render_table(
    head: Sequence[str],
    rows: Sequence[Sequence[Cell]],
    right: Sequence[bool],
    fmt: Format = "md",
    *,
    digits: int = 1,
    intervals: bool = True,
    bold_best: bool = False,
    caption: str = "",
) -> str:
    """One table in ``fmt``: ``md`` (:func:`table_lines`), ``latex`` (a booktabs ``table``
    with ``caption``) or ``csv`` (a mean and a half-width column for every number column).
    ``intervals``: write the ± half-widths; ``bold_best``: the highest mean of each number
    column in bold (every metric here is higher-is-better)."""
    if len(head) != len(right) or any(len(row) != len(head) for row in rows):
        raise ValueError(f"a table of {len(head)} columns needs as many cells in every row")
    best = _best_per_column(rows, digits) if bold_best else set()
    if fmt == "csv":
        return _csv(head, rows, digits, intervals)
    if fmt == "latex":
        return _latex(head, rows, right, digits, intervals, best, caption)
    if fmt != "md":
        raise ValueError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    text = [[_text(c, digits, intervals, (i, j) in best, "md") for j, c in enumerate(row)]
            for i, row in enumerate(rows)]  # fmt: skip
    return "\n".join(table_lines(head, text, right))


def _best_per_column(rows: Sequence[Sequence[Cell]], digits: int) -> set[tuple[int, int]]:
    """(row, column) of each number column's highest mean as printed (ties: all of them)."""
    found: set[tuple[int, int]] = set()
    for j in range(len(rows[0]) if rows else 0):
        values = {
            i: round(c.mean, digits) for i, row in enumerate(rows) if isinstance(c := row[j], Value)
        }
        if values:
            top = max(values.values())
            found |= {(i, j) for i, v in values.items() if v == top}
    return found


def _text(cell: Cell, digits: int, intervals: bool, bold: bool, fmt: str) -> str:
    if cell is None:
        return "-"
    if isinstance(cell, str):
        return latex_escape(cell) if fmt == "latex" else cell
    mean = f"{cell.mean:.{digits}f}"
    half = cell.half_width if intervals else None
    if fmt == "latex":
        mean = f"\\textbf{{{mean}}}" if bold else mean
        has = half is not None and not math.isnan(half)
        return f"{mean} $\\pm$ {half:.{digits}f}" if has else mean
    text = format_interval(cell.mean, half, digits)
    return f"**{text}**" if bold else text


_LATEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
                  "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
                  "\\": r"\textbackslash{}", "±": r"$\pm$"}  # fmt: skip


def latex_escape(text: str) -> str:
    """``text`` safe inside a LaTeX table cell or caption."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def _latex(
    head: Sequence[str],
    rows: Sequence[Sequence[Cell]],
    right: Sequence[bool],
    digits: int,
    intervals: bool,
    best: set[tuple[int, int]],
    caption: str,
) -> str:
    spec = "".join("r" if r else "l" for r in right)
    body = [" & ".join(_text(c, digits, intervals, (i, j) in best, "latex")
                       for j, c in enumerate(row)) + r" \\" for i, row in enumerate(rows)]  # fmt: skip
    lines = [r"\begin{table}[t]", r"\centering", r"\small"]
    lines += [rf"\caption{{{latex_escape(caption)}}}"] if caption else []
    lines += [rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
              " & ".join(latex_escape(h) for h in head) + r" \\", r"\midrule", *body,
              r"\bottomrule", r"\end{tabular}", r"\end{table}"]  # fmt: skip
    return "\n".join(lines)


def _csv(head: Sequence[str], rows: Sequence[Sequence[Cell]], digits: int, intervals: bool) -> str:
    """A header, then one line per row; a number column is its mean and, with ``intervals``,
    a ``<column> ±`` column of its half-width (empty without one)."""
    numeric = [any(isinstance(row[j], Value) for row in rows) for j in range(len(head))]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    pairs = [
        (name, f"{name} ±") if numeric[j] and intervals else (name,) for j, name in enumerate(head)
    ]
    writer.writerow([name for pair in pairs for name in pair])
    for row in rows:
        line: list[Any] = []
        for j, c in enumerate(row):
            if not numeric[j]:
                line.append("" if c is None else str(c))
                continue
            v = c if isinstance(c, Value) else None
            line.append("" if v is None else round(v.mean, digits + 2))
            if intervals:
                half = None if v is None else v.half_width
                line.append("" if half is None or math.isnan(half) else round(half, digits + 2))
        writer.writerow(line)
    return out.getvalue()


def pyplot():
    """matplotlib's pyplot on the Agg backend: files only, never a window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path) -> list[Path]:
    """``path`` (PNG) and its vector twins (``VECTOR_FORMATS``: PDF, SVG), then close ``fig``."""
    paths = [path, *(path.with_suffix(suffix) for suffix in VECTOR_FORMATS)]
    try:
        for out in paths:
            fig.savefig(out, dpi=150 if out.suffix == ".png" else None)
    finally:
        pyplot().close(fig)
    return paths


def clipped_errors(means: Sequence[float], halves: Sequence[float | None]) -> list[list[float]]:
    """Asymmetric error bars [[below], [above]] of 95 % intervals, cut at 0 and 100 % (an SR
    interval of two seeds reaches below 0; a percentage never does)."""
    half = [0.0 if h is None or math.isnan(h) else h for h in halves]
    return [[min(h, m) for m, h in zip(means, half, strict=True)],
            [min(h, max(0.0, 100.0 - m)) for m, h in zip(means, half, strict=True)]]  # fmt: skip


def plot_sr_per_horizon(
    lines: Mapping[str, Sequence[Point]], horizons: Sequence[int], title: str, path: Path
) -> list[Path]:
    """SR against T, one line per label in its method's colour (dashed: with the GT ends), the
    lines dodged sideways so their error bars (the 95 % interval, cut to [0, 100]) do not
    overlap; the files written (PNG, PDF, SVG)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    width = 0.24 / max(1, len(lines))  # a horizon's points spread over a quarter of the gap
    top = 0.0
    for i, (label, points) in enumerate(lines.items()):
        dodge = (i - (len(lines) - 1) / 2) * width
        ts, means = [t + dodge for t, _, _ in points], [m for _, m, _ in points]
        err = clipped_errors(means, [h for _, _, h in points])
        top = max([top, *(m + e for m, e in zip(means, err[1], strict=True))])
        ax.errorbar(ts, means, yerr=err, marker="o", capsize=3, label=label,
                    color=method_colour(label), linestyle="--" if "GT ends" in label else "-")  # fmt: skip
    ax.set_xticks(list(horizons))
    ax.set_ylim(0, min(100.0, top * 1.1 + 1.0))
    ax.set(xlabel="horizon T", ylabel="SR (%)", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
