"""The report of an experiment: ``tables.json`` (the numbers) and ``tables.md``, ``tables.tex``
(booktabs, best in bold) and ``tables.csv`` (rendered from it by ``clad.evaluation.render``), in
the paper's layout, with a plot of SR per horizon.

A row is one method on one dataset. With training seeds, each seed's value is its cell's mean
over the sampling seeds, and the row gives the mean and a 95 % t-interval over the training
seeds (sampling seeds nested); a baseline has no training, so its interval is over sampling
seeds. Every row says which, and its checkpoint selection. For real datasets the paper's
published numbers stand in their own ``paper`` columns; for simulated data a sentence says that
no published number is comparable.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from clad.evaluation.intervals import mean_interval
from clad.evaluation.metrics import METRIC_NAMES
from clad.evaluation.render import (
    Cell,
    Format,
    Value,
    format_interval,
    latex_escape,
    method_label,
    plot_sr_per_horizon,
    render_table,
)
from clad.experiments.published import LAYOUT, TITLES, published

METRICS = ("sr", "macc", "msiou")
SIMULATED = (
    "These numbers are on simulated data: no published CrossTask, COIN, NIV or FMB number "
    "(the paper's included) is comparable with them."
)
README_BEGIN = (
    "<!-- clad-exp report --readme: begin (tests/clad/test_exp.py keeps it in agreement) -->"
)
README_END = "<!-- clad-exp report --readme: end -->"


NAMES = {"crosstask": "CrossTask", "coin": "COIN", "niv": "NIV", "fmb": "FMB"}
PAPER_PROTOCOL = "clad-paper"
ENDS_TITLES = {"no": " — without the GT ends", "yes": " — with the GT ends"}


def build_tables(
    spec: str, simulated: bool, records: list[dict[str, Any]], spec_digest: str
) -> dict[str, Any]:
    """tables.json's content from the cells' records (failed or unfinished cells left out);
    the fair protocol's cells (evaluated without and with the GT ends) give two tables."""
    done = [row for r in records if r.get("state") == "done" for row in rows_of(r)]
    tables = []
    for dataset, ends in dict.fromkeys((r["dataset"], r.get("ends_table")) for r in done):
        mine = [r for r in done if r["dataset"] == dataset and r.get("ends_table") == ends]
        horizons = sorted({r["horizon"] for r in mine})
        metrics = {t: list(LAYOUT.get(dataset, {}).get(t, METRICS)) for t in horizons}
        names = dict.fromkeys(r["name"] for r in mine)
        rows = [_row(dataset, [r for r in mine if r["name"] == n], simulated) for n in names]
        protocols = list(dict.fromkeys(r["protocol"] for r in rows if r.get("protocol")))
        title = TITLES.get(dataset, dataset)  # the paper's table, as the paper ran it or plain
        if protocols and protocols != [PAPER_PROTOCOL]:
            title = f"{NAMES.get(dataset, dataset)}: protocol {', '.join(protocols)}"
        title += (" (simulated)" if simulated else "") + ENDS_TITLES.get(ends or "", "")
        table = {"title": title, "dataset": dataset, "horizons": horizons,
                 "metrics": {str(t): m for t, m in metrics.items()}, "rows": rows}  # fmt: skip
        if protocols:
            table["protocols"] = {n: protocol_note(n) for n in protocols}
        tables.append(table)
    engine = {r["name"]: r["engine"] for r in done if r.get("engine")}
    return {
        "spec": spec,
        "spec_digest": spec_digest,
        "simulated": simulated,
        "cells": {r["key"]: r["digest"] for r in done},
        "tables": tables,
        "engine": engine,
        "notes": [SIMULATED] if simulated else [],
    }


def rows_of(record: dict[str, Any]) -> list[dict[str, Any]]:
    """A cell's record, then one per variant of its plans, each a row of its own; a cell
    evaluated without and with the GT ends (the fair protocol) gives both sets, tagged."""
    variants = record.get("variants", [])
    extra = [{**record, "name": f"{record['name']}:{v['method']}", "result": v} for v in variants]
    if record.get("with_ends") is None:
        return [record, *extra]
    first, *more = record["with_ends"]
    ended = [{**record, "result": first, "ends_table": "yes"}]
    ended += [{**record, "name": f"{record['name']}:{v['method']}", "result": v,
               "ends_table": "yes"} for v in more]  # fmt: skip
    return [{**r, "ends_table": "no"} for r in (record, *extra)] + ended


def protocol_note(name: str) -> str:
    """One line on a protocol under the table its rows are in."""
    from clad.protocols import load_protocol

    protocol = load_protocol(name)
    peer = f" ({protocol.peer})" if protocol.peer else ""
    return f"{protocol.about}{peer}"


def _row(dataset: str, records: list[dict[str, Any]], simulated: bool) -> dict[str, Any]:
    first = records[0]["result"]
    values: dict[str, dict[str, Any]] = {}
    for horizon in sorted({r["horizon"] for r in records}):
        at = [r for r in records if r["horizon"] == horizon]
        values[str(horizon)] = {m: _interval(at, m) for m in METRICS}
    seeds = sorted({r["seed"] for r in records if r["seed"] is not None})
    n_sampling = len(first["seeds"])
    over = (
        f"training seeds {seeds}, each the mean of {n_sampling} sampling seeds"
        if seeds
        else f"{n_sampling} sampling seeds (no training)"
    )
    protocol = records[0].get("protocol")
    row = {
        "name": records[0]["name"],
        "method": first["method"],
        "gt_ends": first["gt_ends"],
        "select": records[0]["select"],
        "recipe": records[0]["recipe"],
        "sampler": first["sampler"],
        "interval_over": over,
        "values": values,
        "paper": {},
    }
    if protocol is None:  # a plain spec: the paper's numbers beside real data
        paper = {} if simulated else published(dataset, first["method"], first["gt_ends"])
        return {**row, "paper": {str(t): v for t, v in paper.items()}}
    return _with_protocol(row, records, protocol, dataset, simulated)


def _with_protocol(
    row: dict[str, Any], records: list[dict[str, Any]], name: str, dataset: str, simulated: bool
) -> dict[str, Any]:
    """A row run under a protocol: which, its selection period, its metric variants (ours,
    beside the rest) and, on real data, the numbers published under that protocol."""
    from clad.protocols import load_protocol

    protocol = load_protocol(name)
    variants = list(records[0].get("metric_variants", []))
    for horizon, by_metric in row["values"].items():
        at = [r for r in records if str(r["horizon"]) == horizon]
        by_metric |= {m: _interval(at, m) for m in variants}
    row |= {"protocol": name, "select_every": records[0].get("select_every", "-")}
    row |= {"metric_variants": variants, "store_dataset": records[0].get("store_dataset")}
    if simulated:
        return row
    if protocol.paper_published:
        paper = published(dataset, row["method"], row["gt_ends"])
        return {**row, "paper": {str(t): v for t, v in paper.items()}}
    theirs = protocol.published.get(dataset)
    if theirs is not None and (protocol.method is None or protocol.method == _method_of(row)):
        row["published"] = {str(t): dict(v) for t, v in theirs.values.items()}
        row["published_source"] = f"{protocol.peer}: {theirs.source}"
    return row


def _method_of(row: dict[str, Any]) -> str:
    """The planner name of a row's label (``PDPP`` -> ``pdpp``; a variant row has none)."""
    from clad.planners import PLANNERS

    label = row["method"].lower().replace(" ", "")
    return next((name for name in PLANNERS if name == label), "")


def _interval(records: list[dict[str, Any]], metric: str) -> dict[str, Any]:
    if records[0]["seed"] is None:  # a baseline: its own interval over sampling seeds
        iv = records[0]["result"]["metrics"][metric]
        return {"mean": iv["mean"], "half_width": iv["half_width"], "n": iv["n_seeds"]}
    interval = mean_interval([r["result"]["metrics"][metric]["mean"] for r in records])
    half = None if interval.n == 1 else interval.half_width
    return {"mean": interval.mean, "half_width": half, "n": interval.n}


def spec_digest(cells: list[Any], world: dict[str, int] | None = None) -> str:
    """One digest of every cell's config digest (the store left out) and the simulated world's
    size where the spec sets it: it changes with any setting the spec or the code decides, so a
    stale README table fails its test."""
    keys = sorted(f"{c.key}:{c.config_digest}" for c in cells)
    keys += [f"world:{json.dumps(world, sort_keys=True)}"] if world else []
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()


def _value(v: dict[str, Any] | None) -> Value | None:
    return None if v is None else Value(v["mean"], v["half_width"])


def table_cells(table: dict[str, Any]) -> tuple[list[str], list[list[Cell]], list[bool]]:
    """One table of ``tables.json`` as (head, rows, right-aligned columns): ours, then the
    paper's columns when a row has any, for :func:`clad.evaluation.render.render_table`."""
    cols = [(t, m) for t in table["horizons"] for m in table["metrics"][str(t)]]
    paper = any(row["paper"] for row in table["rows"])
    head = [f"{METRIC_NAMES[m]} T={t}" for t, m in cols]
    head += [f"paper: {METRIC_NAMES[m]} T={t}" for t, m in cols] if paper else []
    rows: list[list[Cell]] = []
    for row in table["rows"]:
        ours = [_value(row["values"].get(str(t), {}).get(m)) for t, m in cols]
        theirs = [str(row["paper"].get(str(t), {}).get(m, "-")) for t, m in cols]
        cells: list[Cell] = [row["method"], "yes" if row["gt_ends"] else "no", row["select"]]
        rows.append([*cells, *ours, *(theirs if paper else []), row["interval_over"]])
    head = ["method", "GT a1/aT", "selection", *head, "interval over"]
    right = [False] * 3 + [True] * (len(head) - 4) + [False]
    return head, rows, right


def render_tables(
    tables: dict[str, Any],
    heading: str = "##",
    fmt: Format = "md",
    intervals: bool = True,
    bold_best: bool | None = None,
) -> str:
    """``tables.json`` in ``fmt`` (``md``, ``latex``: booktabs, one float per dataset;
    ``csv``: one block per dataset under a ``# title`` line), one table per dataset, ours then
    the paper's columns. ``bold_best`` (default: in LaTeX only) sets each column's best in
    bold; ``intervals`` keeps the ± half-widths."""
    bold = fmt == "latex" if bold_best is None else bold_best
    lines = []
    for table in tables["tables"]:
        head, rows, right, below = (
            protocol_cells(table) if "protocols" in table else (*table_cells(table), [])
        )
        options: dict[str, Any] = {"intervals": intervals, "bold_best": bold}
        if fmt == "latex":
            lines += [
                render_table(head, rows, right, "latex", caption=table["title"], **options),
                *(latex_escape(n) for n in below),
                "",
            ]
        elif fmt == "csv":
            lines += [f"# {table['title']}", render_table(head, rows, right, "csv", **options)]
            lines += [f"# {n}" for n in below]
        else:
            lines += [
                f"{heading} {table['title']}",
                "",
                render_table(head, rows, right, **options),
                "",
                *below,
                *([""] if below else []),
            ]
    notes = [latex_escape(n) if fmt == "latex" else n for n in tables["notes"]]
    if fmt == "csv":
        return "\n".join([*lines, *(f"# {n}" for n in notes)]) + "\n"
    lines += [*notes, ""] if notes else []
    return "\n".join(lines)


VARIANT = "mIoU†"  # a row's protocol's own mIoU (METRIC_NAMES of its metric_variants)


def protocol_cells(
    table: dict[str, Any],
) -> tuple[list[str], list[list[Cell]], list[bool], list[str]]:
    """A table whose rows ran under protocols, as (head, rows, right, notes below it): per row
    the protocol, the GT ends and the selection (split, period); ours per horizon with the
    protocol's own mIoU; then the numbers published under that protocol, our SR's difference
    from them, and (in the notes) the protocols and the sources."""
    horizons = table["horizons"]
    cols = [(t, m) for t in horizons for m in table["metrics"][str(t)]]
    shown = any(row.get("published") for row in table["rows"])
    paper = any(row["paper"] for row in table["rows"])
    variants = any(row.get("metric_variants") for row in table["rows"])
    head = ["method", "protocol", "GT a1/aT", "selection"]
    head += [f"{METRIC_NAMES[m]} T={t}" for t, m in cols]
    head += [f"{VARIANT} T={t}" for t in horizons] if variants else []
    if shown:
        head += [f"published: {m} T={t}" for t in horizons for m in ("SR", "mAcc", VARIANT)]
        head += [f"Δ SR T={t}" for t in horizons]
    if paper:
        head += [f"paper: {METRIC_NAMES[m]} T={t}" for t, m in cols]
    rows = [_protocol_row(row, horizons, cols, shown, paper, variants) for row in table["rows"]]
    head.append("interval over")
    right = [False] * 4 + [True] * (len(head) - 5) + [False]
    notes = [f"Protocol {name}: {about}." for name, about in table["protocols"].items()]
    notes += [
        f"{VARIANT}: the mIoU the row's protocol reports (mIoU (batch 256): the PDPP family's "
        "IoU over each batch's action sets; mIoU (SCHEMA): its bitwise IoU of the action ids)."
    ] if variants else []  # fmt: skip
    sources = {
        r["method"]: r["published_source"] for r in table["rows"] if r.get("published_source")
    }
    notes += [f"Published {method}: {source}." for method, source in sources.items()]
    return head, rows, right, notes


def _protocol_row(
    row: dict[str, Any], horizons: list[int], cols: list[tuple[int, str]], shown: bool,
    paper: bool, variants: bool,
) -> list[Cell]:  # fmt: skip
    values = row["values"]
    variant = (row.get("metric_variants") or [None])[0]
    select = row["select"] + (f" ({row['select_every']})" if row["select"] != "-" else "")
    cells: list[Cell] = [row["method"], row.get("protocol", "-"), "yes" if row["gt_ends"] else "no"]
    cells += [select, *(_value(values.get(str(t), {}).get(m)) for t, m in cols)]
    if variants:
        cells += [
            _value(values.get(str(t), {}).get(variant)) if variant else None for t in horizons
        ]
    if shown:
        theirs = row.get("published", {})
        for t in horizons:
            got = theirs.get(str(t), {})
            cells += [_num(got.get("sr")), _num(got.get("macc")), _num(got.get(variant or ""))]
        cells += [
            _delta(values.get(str(t), {}).get("sr"), theirs.get(str(t), {})) for t in horizons
        ]
    if paper:
        cells += [str(row["paper"].get(str(t), {}).get(m, "-")) for t, m in cols]
    return [*cells, row["interval_over"]]


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _delta(ours: dict[str, Any] | None, theirs: dict[str, float]) -> Cell:
    """Our SR's mean minus the published SR, with our interval's half-width."""
    if ours is None or "sr" not in theirs:
        return None
    # text, not a Value: a difference is no column's "best"
    return format_interval(ours["mean"] - theirs["sr"], ours["half_width"], 1)


def render_readme(tables: dict[str, Any]) -> str:
    """The README's results section body: the tables, between the markers the test reads."""
    return "\n".join([README_BEGIN, "", render_tables(tables, "####").rstrip(), "", README_END])


def write_report(tables: dict[str, Any], out: Path) -> list[Path]:
    """``tables.json``, ``tables.{md,tex,csv}`` and ``plots/sr_per_horizon_<dataset>.png`` (with
    its PDF and SVG twins) under ``out``."""
    (out / "plots").mkdir(parents=True, exist_ok=True)
    (out / "tables.json").write_text(json.dumps(tables, indent=2) + "\n")
    paths = [out / "tables.json"]
    formats: tuple[tuple[str, Format], ...] = (("md", "md"), ("tex", "latex"), ("csv", "csv"))
    for suffix, fmt in formats:
        paths.append(out / f"tables.{suffix}")
        paths[-1].write_text(render_tables(tables, fmt=fmt))
    for table in tables["tables"]:
        paths += _plot(table, out / "plots" / f"sr_per_horizon_{table['dataset']}.png")
    return paths


def _plot(table: dict[str, Any], path: Path) -> list[Path]:
    """SR against T, one line per row, error bars = the row's 95 % interval."""
    lines = {}
    for row in table["rows"]:
        ts = [t for t in table["horizons"] if str(t) in row["values"]]
        srs = [row["values"][str(t)]["sr"] for t in ts]
        points = [(t, v["mean"], v["half_width"]) for t, v in zip(ts, srs, strict=True)]
        label = method_label(row["method"], row["gt_ends"])
        lines[f"{label} [{row['name']}]" if label in lines else label] = points
    return plot_sr_per_horizon(lines, table["horizons"], table["title"], path)
