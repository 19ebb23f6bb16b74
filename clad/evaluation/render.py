"""Drawing results, for ``clad-eval``'s report and ``clad-exp``'s tables alike: Markdown table
lines, a mean with its 95 % interval as text, a method's label and the plot of SR per horizon.

The callers decide what goes in the rows (one evaluation's sampling seeds, or an experiment's
training seeds); this module only decides how a row and a plot look.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

# one point of a line: (horizon T, mean SR, half-width of its 95 % interval or None)
Point = tuple[int, float, float | None]


def format_interval(mean: float, half_width: float | None, digits: int) -> str:
    """``"12.34 ± 0.56"``, or the mean alone when there is no interval (None or NaN: one seed)."""
    if half_width is None or math.isnan(half_width):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half_width:.{digits}f}"


def method_label(method: str, gt_ends: bool) -> str:
    """A plot legend's name of a row: the method, marked when it got the GT first/last actions."""
    return method + (" (GT ends)" if gt_ends else "")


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


def pyplot():
    """matplotlib's pyplot on the Agg backend: files only, never a window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_sr_per_horizon(
    lines: Mapping[str, Sequence[Point]], horizons: Sequence[int], title: str, path: Path
) -> None:
    """SR against T, one line per label, error bars = the 95 % interval (none for one seed)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, points in lines.items():
        err = [0.0 if h is None or math.isnan(h) else h for _, _, h in points]
        ts, means = [t for t, _, _ in points], [m for _, m, _ in points]
        ax.errorbar(ts, means, yerr=err, marker="o", capsize=4, label=label)
    ax.set_xticks(list(horizons))
    ax.set(xlabel="horizon T", ylabel="SR (%)", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
