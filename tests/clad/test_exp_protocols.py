"""The protocol specs end to end on the simulated default, at tiny budgets: reproduce-crosstask
(each baseline under its own protocol, SCHEMA on its own curation), fair-crosstask (two tables,
without and with the GT ends) and paper-crosstask (the paper's ends); every report says, per
row, the protocol, the selection and the ends, and sets no published number beside the store
the simulator made (its ingest says so)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from clad.demo import build_store
from clad.experiments.report import run_experiment
from clad.experiments.spec import ExperimentSpec, load_spec

KEEP = {
    "reproduce-crosstask": ("pdpp", "kepp", "schema"),
    "fair-crosstask": ("clad", "schema", "random"),
    "paper-crosstask": ("clad", "pdpp", "random"),
}


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    """Both curations of a tiny simulated world, as `clad-data prepare --curation pdpp
    --curation schema` builds them (a store given with --store: only its provenance says
    that it is simulated)."""
    out = tmp_path_factory.mktemp("protocols")
    curations = {"pdpp": ("kepp", "pdpp"), "schema": ("schema",)}
    world = {"tasks": 2, "videos_per_task": 8, "dim": 16}
    return build_store(out, world, say=lambda _: None, curations=curations)[1]


def tiny(name: str) -> ExperimentSpec:
    """The shipped spec at T = 3, one training seed, the tiny preset, the simulated states."""
    spec = load_spec(name)
    methods = []
    for m in spec.methods:
        if m.name in KEEP[name]:
            sets = tuple(o.replace("=clip", "=sim") for o in m.overrides)
            methods.append(dataclasses.replace(m, preset=None if m.is_baseline else "tiny",
                                               overrides=sets))  # fmt: skip
    return dataclasses.replace(spec, horizons=(3,), training_seeds=(0,), sampling_seeds=2,
                               device="cpu", methods=tuple(methods))  # fmt: skip


def run(name: str, store: str, tmp_path: Path) -> dict:
    out = run_experiment(tiny(name), store, str(tmp_path / name), say=lambda _: None, threads=1)
    tables = json.loads((out / "tables.json").read_text())
    assert tables["simulated"]  # from the store's provenance: the spec has a --store
    for table in tables["tables"]:
        for row in table["rows"]:
            assert not row["paper"] and "published" not in row, row["name"]
    return tables | {"md": (out / "tables.md").read_text()}


def test_reproduce_runs_each_baseline_under_its_own_protocol(store, tmp_path):
    tables = run("reproduce-crosstask", store, tmp_path)
    (table,) = tables["tables"]
    rows = {row["name"]: row for row in table["rows"]}
    assert {name: row["protocol"] for name, row in rows.items()} == {
        "pdpp": "pdpp", "kepp": "kepp", "schema": "schema", "schema:SCHEMA (argmax)": "schema",
    }  # fmt: skip
    assert (rows["pdpp"]["select"], rows["pdpp"]["select_every"]) == ("test-peer", "1000 steps")
    assert (rows["schema"]["select_every"], rows["schema"]["store_dataset"]) == (
        "1 epochs", "crosstask-schema",
    )  # fmt: skip
    assert not any(row["gt_ends"] for row in rows.values())  # the peers give no ends
    assert "miou_schema" in rows["schema"]["values"]["3"]
    assert "miou_batch" in rows["kepp"]["values"]["3"]
    assert "| PDPP | pdpp | no | test-peer (1000 steps) |" in tables["md"]
    assert "Protocol schema: SCHEMA's code" in tables["md"]


def test_fair_gives_two_tables_without_and_with_the_ends_for_every_method(store, tmp_path):
    tables = run("fair-crosstask", store, tmp_path)
    without, with_ends = tables["tables"]
    assert without["title"].endswith("without the GT ends")
    assert with_ends["title"].endswith("with the GT ends")
    assert not any(row["gt_ends"] for row in without["rows"])
    assert all(row["gt_ends"] for row in with_ends["rows"])  # CLAD too
    assert {row["select"] for row in without["rows"]} == {"val", "-"}  # no test-split selection
    assert [row["method"] for row in with_ends["rows"]][0] == "CLAD"


def test_the_papers_protocol_gives_the_baselines_the_ends_and_not_clad_or_random(store, tmp_path):
    tables = run("paper-crosstask", store, tmp_path)
    (table,) = tables["tables"]
    ends = {row["method"]: row["gt_ends"] for row in table["rows"]}
    assert ends == {"CLAD": False, "PDPP": True, "random": False}
    selects = {row["method"]: row["select"] for row in table["rows"]}
    assert selects == {"CLAD": "val", "PDPP": "test-peer", "random": "-"}
    assert table["title"].startswith("Table I: CrossTask")


def _record(name: str, method: str, seed: int, sr: float, protocol: str, gt_ends: bool) -> dict:
    metric = {"mean": sr, "half_width": 0.0, "n_seeds": 1}
    metrics = {m: metric for m in ("sr", "macc", "msiou", "miou_batch", "miou_schema")}
    result = {"method": method, "gt_ends": gt_ends, "sampler": "ddim:10", "seeds": [0],
              "metrics": metrics}  # fmt: skip
    return {"key": f"{name}_s{seed}", "state": "done", "digest": "d", "name": name,
            "dataset": "crosstask", "setting": "schema", "horizon": 3, "seed": seed,
            "select": "test-peer", "recipe": "", "engine": [], "result": result,
            "protocol": protocol, "metric_variants": ["miou_schema"], "select_every": "1 epochs",
            "store_dataset": "crosstask-schema", "with_ends": None}  # fmt: skip


def test_on_a_real_release_a_row_stands_beside_the_number_of_its_own_protocol():
    from clad.experiments.tables import build_tables, render_tables

    records = [_record("schema", "SCHEMA", s, 30.0 + 2 * s, "schema", False) for s in (0, 1)]
    records += [_record("pdpp", "PDPP", 0, 40.0, "clad-paper", True)]
    records += [_record("random", "random", 0, 0.0, "clad-paper", True)]  # not the paper's ends
    tables = build_tables("x", False, records, "digest")
    schema, pdpp, random = tables["tables"][0]["rows"]
    assert schema["published"]["3"] == {"sr": 31.83, "macc": 57.31, "miou_schema": 78.33}
    assert schema["published_source"].startswith("WenliangGuo/SCHEMA@15e64be0d3: README.md:L95")
    assert pdpp["paper"]["3"]["sr"] == 50.94 and "published" not in pdpp  # the paper's Table I
    assert random["paper"] == {}  # the paper's random row had no GT ends
    md = render_tables(tables)
    assert "| SCHEMA | schema | no | test-peer (1 epochs) | 31.0 ± 12.7 |" in md
    # published SR, mAcc, its mIoU, then our SR's difference from theirs with our interval
    assert "| 31.83 | 57.31 | 78.33 | -0.8 ± 12.7 |" in md
    assert "Published SCHEMA: WenliangGuo/SCHEMA@15e64be0d3: README.md:L95-96" in md
