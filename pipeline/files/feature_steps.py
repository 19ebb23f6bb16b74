"""Steps carried by feature files (NIV) replace the csv steps; disagreements are reported.

docs/design.md §2: the released NIV feature files carry ``steps_ids``, ``steps_starts`` and
``steps_ends``, and the reference curation uses those. Their times are seconds, like the csvs
(six ``repot`` videos are the csv times x 25/30); ``steps_ids`` are used as 0-based action
indices, as PDPP's NIV loader uses them (``int(steps_ids[i])`` as the class index). Every video
whose file steps differ from its csv steps is listed with the first difference.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa

from pipeline.store import Store
from schemas import InputError
from schemas.tables import STEPS

TIME_TOLERANCE_S = 0.01  # csvs print two decimals


@dataclass(frozen=True)
class StepsReport:
    """How many videos took their steps from files, and where files and csvs disagree."""

    from_files: int = 0
    disagreements: Mapping[str, str] = field(default_factory=dict)  # video_id -> first difference

    def to_json(self) -> dict[str, Any]:
        return {
            "from_files": self.from_files,
            "n_disagreements": len(self.disagreements),
            "disagreements": dict(self.disagreements),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> StepsReport:
        return cls(data["from_files"], dict(data["disagreements"]))


@dataclass(frozen=True)
class MergedSteps:
    """The new steps table (None when no file carried steps) and its report."""

    table: pa.Table | None
    report: StepsReport


def merge_file_steps(
    store: Store, dataset: str, videos: pa.Table, files: list, scans: list
) -> MergedSteps:
    """Steps table with each video's file steps in place of its csv steps, where it has them."""
    carried = {
        vid: (path, scan.steps)
        for vid, path, scan in zip(videos.column("video_id").to_pylist(), files, scans, strict=True)
        if scan is not None and scan.steps is not None
    }
    if not carried:
        return MergedSteps(None, StepsReport())
    n_actions = store.read_table(dataset, "actions").num_rows
    csv = _rows_by_video(store.read_table(dataset, "steps"))
    rows: list[dict[str, Any]] = []
    disagreements = {}
    for vid in videos.column("video_id").to_pylist():
        if vid not in carried:
            rows.extend(csv.get(vid, []))
            continue
        path, steps = carried[vid]
        new = _file_rows(vid, path, steps, n_actions)
        difference = _first_difference(new, csv.get(vid, []))
        if difference:
            disagreements[vid] = difference
        rows.extend(new)
    table = pa.Table.from_pylist(rows, schema=STEPS)
    return MergedSteps(table, StepsReport(len(carried), disagreements))


def _rows_by_video(steps: pa.Table) -> dict[str, list[dict[str, Any]]]:
    by_video: dict[str, list[dict[str, Any]]] = {}
    for row in steps.select(STEPS.names).to_pylist():
        by_video.setdefault(row["video_id"], []).append(row)
    for rows in by_video.values():
        rows.sort(key=lambda r: r["order"])
    return by_video


def _file_rows(vid: str, path: str, steps, n_actions: int) -> list[dict[str, Any]]:
    rows = []
    for order, (action, start, end) in enumerate(
        zip(steps.ids, steps.starts, steps.ends, strict=True)
    ):
        if not 0 <= action < n_actions:
            raise InputError(
                path, f"step {order}: id {action} outside [0, {n_actions})", "steps_ids"
            )
        rows.append(
            {
                "video_id": vid,
                "order": order,
                "action_index": int(action),
                "start_s": float(start),
                "end_s": float(end),
            }
        )
    return rows


def _first_difference(file_rows: list[dict], csv_rows: list[dict]) -> str | None:
    """A one-line description of the first way the file steps differ from the csv, or None."""
    if len(file_rows) != len(csv_rows):
        return f"{len(file_rows)} steps in the file, {len(csv_rows)} in the csv"
    for i, (f, c) in enumerate(zip(file_rows, csv_rows, strict=True)):
        if f["action_index"] != c["action_index"]:
            return (
                f"step {i}: action {f['action_index']} in the file, {c['action_index']} in the csv"
            )
        if (
            abs(f["start_s"] - c["start_s"]) > TIME_TOLERANCE_S
            or abs(f["end_s"] - c["end_s"]) > TIME_TOLERANCE_S
        ):
            ratio = f["end_s"] / c["end_s"] if c["end_s"] else float("nan")
            return (
                f"step {i}: file [{f['start_s']:.2f}, {f['end_s']:.2f}] s, csv "
                f"[{c['start_s']:.2f}, {c['end_s']:.2f}] s (end ratio {ratio:.3f})"
            )
    return None
