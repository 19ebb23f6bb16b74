"""The paper's published numbers (``the CLAD paper``, Tables I-VI), facts to print beside ours.

Keyed by (dataset, method label as the paper prints it) -> {T: {metric: value}}; a metric the
paper leaves out (SCHEMA's mSIoU, SR-only columns at T = 5, 6 of Table I) is absent. They are
shown for real datasets only, in their own columns, never mixed with ours.
"""

from __future__ import annotations

import re

_M = ("sr", "macc", "msiou")


def _row(*values: float | None) -> dict[str, float]:
    return {m: v for m, v in zip(_M, values, strict=False) if v is not None}


PUBLISHED: dict[tuple[str, str], dict[int, dict[str, float]]] = {
    # Table I: CrossTask (T = 5, 6: SR only)
    ("crosstask", "Random"): {3: _row(0, 1.02, 1.7), 4: _row(0, 1, 1.83), 5: _row(0), 6: _row(0)},
    ("crosstask", "PDPP"): {3: _row(50.94, 83.65, 79.44), 4: _row(27.86, 72.69, 74.16), 5: _row(16.57), 6: _row(9.98)},
    ("crosstask", "ActionDiffusion"): {3: _row(46.35, 82.12, 77.48), 4: _row(23.61, 70.64, 72.32), 5: _row(14.17), 6: _row(8.13)},
    ("crosstask", "SCHEMA"): {3: _row(47.06, 82.35), 4: _row(27.66, 71.77), 5: _row(15.77), 6: _row(10.1)},
    ("crosstask", "KEPP"): {3: _row(47.98, 82.66, 77.94), 4: _row(26.76, 72.52, 73.22), 5: _row(16.08), 6: _row(9.59)},
    ("crosstask", "CLAD"): {3: _row(59.35, 84.56, 80.61), 4: _row(34.09, 74.3, 74.85), 5: _row(21.42), 6: _row(12.66)},
    # Table II: COIN
    ("coin", "Random"): {3: _row(0, 0.11, 0.18), 4: _row(0, 0.1, 0.19)},
    ("coin", "PDPP"): {3: _row(38.73, 79.58, 75.54), 4: _row(21.6, 69.46, 73.21)},
    ("coin", "ActionDiffusion"): {3: _row(38.5, 79.5, 75.5), 4: _row(20.63, 68.21, 72.33)},
    ("coin", "SCHEMA"): {3: _row(46.82, 82.27), 4: _row(30.08, 70.97)},
    ("coin", "KEPP"): {3: _row(36.87, 78.96, 73.91), 4: _row(21.15, 67.94, 71.11)},
    ("coin", "CLAD"): {3: _row(60.75, 79.58, 79.07), 4: _row(42.15, 73.01, 77.17)},
    # Table III: NIV
    ("niv", "Random"): {3: _row(0, 2.59, 3.44), 4: _row(0, 1.86, 3.41)},
    ("niv", "PDPP"): {3: _row(40.37, 80.12, 75), 4: _row(27.51, 69.65, 71.38)},
    ("niv", "ActionDiffusion"): {3: _row(37.41, 79.14, 73.46), 4: _row(19.65, 63.76, 65)},
    ("niv", "SCHEMA"): {3: _row(41.44, 80.48), 4: _row(30.90, 68.84)},
    ("niv", "KEPP"): {3: _row(39.63, 79.88, 74.01), 4: _row(26.64, 67.90, 71.37)},
    ("niv", "CLAD"): {3: _row(70.74, 84.81, 86.98), 4: _row(56.33, 78.82, 84.71)},
    # Table IV: FMB
    ("fmb", "PDPP"): {3: _row(92.35, 95.87, 95.29), 4: _row(86.56, 92.39, 92.43), 5: _row(85.73, 91.82, 95.17), 6: _row(62.67, 79.74, 86.44)},
    ("fmb", "ActionDiffusion"): {3: _row(70.03, 79.02, 80.87), 4: _row(46.72, 64.03, 67.49), 5: _row(35.45, 50.82, 68.86), 6: _row(24.98, 49.05, 69.35)},
    ("fmb", "KEPP"): {3: _row(92.83, 96.35, 95.74), 4: _row(87.09, 92.59, 92.61), 5: _row(85.45, 91.55, 94.73), 6: _row(60.57, 79.71, 86.91)},
    ("fmb", "CLAD"): {3: _row(100, 100, 100), 4: _row(98.87, 99.44, 99.72), 5: _row(94.7, 97.88, 98.86), 6: _row(70.4, 85.89, 90.35)},
    # Table V: CLAD on visual observations only (T = 3); Table VI: the VAE on language only (NIV)
    ("crosstask", "CLAD (visual-only VAE)"): {3: _row(28.34, 56.38, 62.12)},
    ("coin", "CLAD (visual-only VAE)"): {3: _row(18.94, 42.93, 49.71)},
    ("niv", "CLAD (visual-only VAE)"): {3: _row(24.07, 41.23, 53.85)},
    ("niv", "CLAD (language-only VAE)"): {3: _row(69.26, 84.44, 85.92)},
}  # fmt: skip

TITLES = {
    "crosstask": "Table I: CrossTask",
    "coin": "Table II: COIN",
    "niv": "Table III: NIV",
    "fmb": "Table IV: FMB",
}
# the metrics of each horizon's columns in the paper's layout (Table I: SR only at T = 5, 6)
LAYOUT: dict[str, dict[int, tuple[str, ...]]] = {"crosstask": {5: ("sr",), 6: ("sr",)}}


def _norm(label: str) -> str:
    return re.sub(r"[^a-z0-9()]+", "", label.lower())


def paper_gt_ends(label: str) -> bool:
    """Whether the paper's row of ``label`` had the ground-truth ends: every baseline's did
    (clad-paper.tex:L265), CLAD's and random's did not (L262, L282)."""
    name = _norm(label)
    return not (name.startswith("clad") or name == "random")


def published(dataset: str, label: str, gt_ends: bool | None = None) -> dict[int, dict[str, float]]:
    """The paper's numbers of ``label`` (ours: ``random`` matches its ``Random``), or {}; with
    ``gt_ends``, only when the paper's row had the same ends (a row is set beside a published
    row of the same protocol only)."""
    if gt_ends is not None and gt_ends != paper_gt_ends(label):
        return {}
    for (d, name), values in PUBLISHED.items():
        if d == dataset and _norm(name) == _norm(label):
            return values
    return {}
