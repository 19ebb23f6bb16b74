"""The materialised windows of one setting and horizon, checked before anyone trusts them.

``open_windows`` is what ``WindowStore.open`` reads through and ``clad-data validate`` checks
with, so the two agree: the committed group present, its attributes against the windows table's
rows and the manifest's count, every array's metadata and chunks (``schemas.arrays``), then the
labels against the actions and tasks tables and ``SPLITS``. ``obs`` and ``text`` come back as
checked handles: the caller decides whether they fit in memory and checks values as it reads.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from schemas import layout
from schemas.arrays import Expect, load_checked, open_checked
from schemas.errors import StoreError
from schemas.groups import WindowsAttrs
from schemas.tables import SPLITS

if TYPE_CHECKING:
    from schemas.reader import Array, StoreReader

REPORT_WINDOWS = "windows"  # the materialise stage's report: how many windows it wrote


@dataclass(frozen=True)
class CheckedWindows:
    """One windows group whose metadata, chunks, labels and min-max passed the checks."""

    attrs: WindowsAttrs
    where: str  # the group's location in the store
    actions: np.ndarray  # int [W, T], each in [0, A)
    task: np.ndarray  # int [W], each in [0, C)
    split: np.ndarray  # int8 [W], index into SPLITS
    norm: Mapping[str, np.ndarray]  # obs_min, obs_max [O]; text_min, text_max [Dt] with text
    obs: Array  # float32 [W, 2, O], values not read yet
    text: Array | None  # float32 [W, 2, Dt]; None: materialised without text


def rerun_windows(dataset: str, setting: str, horizon: int) -> str:
    """The command that rewrites one windows group."""
    return f"clad-data windows --dataset {dataset} --setting {setting} --T {horizon} --force"


def open_windows(
    reader: StoreReader,
    dataset: str,
    setting: str,
    horizon: int,
    record: Mapping[str, Any],
    vocabulary: tuple[int, int],
) -> CheckedWindows:
    """The checked windows group of ``setting`` and ``horizon``; ``record``: its committed
    materialise stage; ``vocabulary``: (tasks, actions), the rows of those tables."""
    path = layout.window_group(setting, horizon)
    where, rerun = reader.path(dataset, path), rerun_windows(dataset, setting, horizon)
    missing = f"committed in the manifest, but its arrays are missing: re-run {rerun}"
    group = reader.read_group(dataset, path, missing)
    attrs = WindowsAttrs.from_attrs(group.attrs, where)
    if attrs.digest != record.get("digest"):
        raise StoreError(where, f"arrays do not match the manifest: re-run {rerun}", "digest")
    _check_attrs(reader, dataset, attrs, record, where, (setting, horizon))
    expect = _expectations(attrs, rerun)
    n_tasks, n_actions = vocabulary
    ids = {
        "actions": (n_actions, "the actions table"),
        "task": (n_tasks, "the tasks table"),
        "split": (len(SPLITS), f"the splits {', '.join(SPLITS)}"),
    }
    loaded = {
        name: load_checked(reader, dataset, f"{path}/{name}", expect[name], ids.get(name))
        for name in expect
        if name not in ("obs", "text")
    }
    text = (
        open_checked(reader, dataset, f"{path}/text", expect["text"]) if "text" in expect else None
    )
    return CheckedWindows(
        attrs,
        where,
        loaded.pop("actions"),
        loaded.pop("task"),
        loaded.pop("split"),
        loaded,
        open_checked(reader, dataset, f"{path}/obs", expect["obs"]),
        text,
    )


def _check_attrs(
    reader: StoreReader,
    dataset: str,
    attrs: WindowsAttrs,
    record: Mapping[str, Any],
    where: str,
    wanted: tuple[str, int],
) -> None:
    """The attributes name this setting and horizon, and their window count is the windows
    table's rows and the manifest's count (when the stage recorded one)."""
    if (attrs.setting, attrs.horizon) != wanted:
        found = layout.windows_name(attrs.setting, attrs.horizon)
        raise StoreError(where, f"attributes describe {found}", "setting")
    m = layout.obs_frames(attrs.setting)
    if attrs.m_frames != m or attrs.obs_dim <= 0 or attrs.obs_dim % m:
        raise StoreError(where, f"obs_dim {attrs.obs_dim} with M = {attrs.m_frames}", "obs_dim")
    table = layout.windows_table(*wanted)
    if not reader.has_table(dataset, table):
        hint = f"re-run clad-data windows --dataset {dataset}"
        raise StoreError(reader.table_path(dataset, table), f"missing table: {hint}", table)
    counts = {"the windows table's rows": reader.table_rows(dataset, table)}
    recorded = record.get("report", {}).get(REPORT_WINDOWS)
    if isinstance(recorded, int) and not isinstance(recorded, bool):
        counts["the manifest's count"] = recorded
    for source, count in counts.items():
        if attrs.n_windows != count:
            raise StoreError(
                where, f"{attrs.n_windows} windows, but {source} says {count}", "n_windows"
            )


def _expectations(attrs: WindowsAttrs, rerun: str) -> dict[str, Expect]:
    """The shape and dtype of every array of the group, from its checked attributes."""
    w, t, o = attrs.n_windows, attrs.horizon, attrs.obs_dim
    sizes = f"W = {w} windows, T = {t}, O = {o}"
    expect = {
        "obs": Expect((w, 2, o), "f", sizes, rerun),
        "actions": Expect((w, t), "i", sizes, rerun),
        "task": Expect((w,), "i", sizes, rerun),
        "split": Expect((w,), "i", sizes, rerun),
        "obs_min": Expect((o,), "f", sizes, rerun),
        "obs_max": Expect((o,), "f", sizes, rerun),
    }
    if attrs.text_encoder is not None:
        dt = attrs.text_dim or 0
        with_text = f"{sizes}, Dt = {dt}"
        expect["text"] = Expect((w, 2, dt), "f", with_text, rerun)
        expect["text_min"] = Expect((dt,), "f", with_text, rerun)
        expect["text_max"] = Expect((dt,), "f", with_text, rerun)
    return expect
