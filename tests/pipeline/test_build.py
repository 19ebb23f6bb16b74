"""``pipeline.build``: the one stage chain, on a tiny simulated world and through ``prepare``.

The simulated world (``pipeline.simulate``) goes through ``build`` as the demo takes it; the
real CrossTask annotations (``../shared/fixtures``) with simulated features go through
``clad-data prepare`` on a loopback server, as ``tests/pipeline/test_prepare.py`` serves them, and every
planner trains on what it prepared (the acceptance of issue 19).
"""

from __future__ import annotations

import hashlib
import json
import re
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.build import BuildConfig, build, curated
from pipeline.cli import main
from pipeline.encoders.text import TextConfig
from pipeline.simulate.crosstask import SimulateConfig, SimulateResult, simulate
from pipeline.stages.states import StatesConfig
from pipeline.store import Store
from schemas import InputError, stages
from schemas.curations import CURATIONS

DATASET = "crosstask"  # the simulated release is in CrossTask's layout
FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "crosstask"
PLANNERS = ("clad", "pdpp", "actiondiffusion", "kepp", "schema")


def snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def sim_config(sim: SimulateResult, states: bool = True, **kw) -> BuildConfig:
    """The demo's chain: its split file, imported text and (by default) state descriptions."""
    text = TextConfig(DATASET, "import", name="sim", embeddings=sim.text_file)
    described = StatesConfig(
        DATASET, sim.descriptors_file, features=sim.state_features_file,
        indices=sim.state_indices_file, name="sim",
    )  # fmt: skip
    return BuildConfig(
        DATASET, sim.release_dir, sim.features_dir, text, horizons=(3, 4), settings=("kepp",),
        split=str(sim.out / "split.txt"), states=described if states else None, workers=1, **kw,
    )  # fmt: skip


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SimulateResult:
    out = tmp_path_factory.mktemp("world") / "sim"
    return simulate(SimulateConfig(out=out, tasks=2, videos_per_task=8, dim=16))


@pytest.fixture(scope="module")
def built(world, tmp_path_factory):
    root = tmp_path_factory.mktemp("built") / "s.zarr"
    lines: list[str] = []
    return root, build(Store(root), sim_config(world), say=lines.append), lines


def test_the_chain_builds_windows_transitions_and_states(built):
    root, result, lines = built
    names = [s.name for s in result.stages]
    assert names == [
        "ingest", "features import", "text", "windows kepp T=3,4", "transitions", "states sim",
    ]  # fmt: skip
    assert all(s.written for s in result.stages) and not result.up_to_date
    assert [line.split("] ")[0] for line in lines if line.startswith("[")] == [
        f"[{n}" for n in names
    ]
    store = Store(root)
    assert {"windows_kepp_T3", "windows_kepp_T4", "transitions"} <= set(store.tables(DATASET))
    assert set(result.windows) == {"windows_kepp_T3", "windows_kepp_T4"}
    group = store.group(DATASET, mode="r")
    assert group["windows/kepp_T3/obs"].shape[0] == result.windows["windows_kepp_T3"]
    assert group["states/sim"].shape[1] == 6
    stages = set(store.manifest(DATASET))
    assert {"transitions", "states:sim", "materialise:kepp_T4", "text:sim"} <= stages


def by_hand(sim: SimulateResult, root: Path) -> Store:
    """The demo's store as its stage calls built it before ``pipeline.build``."""
    from pipeline.distributed import SchedulerConfig
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.features_import import ImportConfig, import_features
    from pipeline.stages.ingest import run_ingest
    from pipeline.stages.materialise import materialise_windows
    from pipeline.stages.states import import_states
    from pipeline.stages.text import embed_actions
    from pipeline.stages.transitions import build_transitions
    from pipeline.stages.windows import WindowsConfig, build_windows

    config, store = sim_config(sim), Store(root)
    run_ingest(store, IngestConfig(DATASET, sim.release_dir, split=str(sim.out / "split.txt")))
    scheduler = SchedulerConfig("threads", workers=1)
    import_features(store, ImportConfig(DATASET, sim.features_dir, scheduler=scheduler))
    embed_actions(store, config.text)
    for horizon in (3, 4):
        build_windows(store, WindowsConfig(DATASET, "kepp", horizon))
        materialise_windows(store, DATASET, "kepp", horizon, text_encoder="sim")
    build_transitions(store, DATASET)
    assert config.states is not None
    import_states(store, config.states)
    return store


def test_the_chain_writes_what_the_stages_write_by_hand(built, world, tmp_path):
    ours, theirs = Store(built[0]), by_hand(world, tmp_path / "by_hand.zarr")
    tables = sorted(theirs.tables(DATASET))
    assert tables == sorted(t for t in ours.tables(DATASET) if "pdpp" not in t)
    for table in tables:
        assert ours.read_table(DATASET, table).equals(theirs.read_table(DATASET, table)), table
    for array in (
        "features",
        "text/sim",
        "states/sim",
        "windows/kepp_T3/obs",
        "windows/kepp_T4/text",
    ):
        mine, other = ours.group(DATASET, mode="r")[array], theirs.group(DATASET, mode="r")[array]
        np.testing.assert_array_equal(mine[:], other[:])
    digests = {s: e["digest"] for s, e in theirs.manifest(DATASET).items()}
    assert {s: ours.manifest(DATASET)[s]["digest"] for s in digests} == digests


def test_a_second_build_is_up_to_date_and_writes_nothing(built, world):
    root, _, _ = built
    before = snapshot(root)
    lines: list[str] = []
    again = build(Store(root), sim_config(world), say=lines.append)
    assert again.up_to_date
    assert all(line.endswith(" s)") and "(up to date, " in line for line in lines), lines
    assert snapshot(root) == before


def test_two_curations_side_by_side_from_one_release(world, tmp_path):
    store = Store(tmp_path / "s.zarr")
    for name in ("pdpp", "schema"):
        build(store, curated(sim_config(world), CURATIONS[name]), say=lambda _: None)
    assert store.datasets() == ["crosstask", "crosstask-schema"]
    pdpp, schema = store.manifest("crosstask"), store.manifest("crosstask-schema")
    stage = stages.windows_stage
    assert {stage("kepp", 3), stage("pdpp", 4), stages.text_stage("sim")} <= set(pdpp)
    assert {stage("schema", 3), stage("schema", 4)} <= set(schema)
    assert not [name for name in schema if name.startswith("text")]
    assert pdpp["transitions"]["params"]["videos"] == "kept"
    assert schema["transitions"]["params"]["videos"] == "features"
    assert schema["ingest"]["params"]["split"] == "plate"  # the simulated release's PlaTe lists
    n_actions = [len(store.read_table(d, "actions")) for d in ("crosstask", "crosstask-schema")]
    assert n_actions == [world.n_actions, world.n_task_steps]  # merged; SCHEMA's task-steps
    assert store.group("crosstask-schema", mode="r")["states/sim"].shape[0] == world.n_task_steps


def test_without_descriptions_there_is_no_states_stage(world, tmp_path):
    result = build(Store(tmp_path / "s.zarr"), sim_config(world, states=False), say=lambda _: None)
    assert result.stages[-1].name == "transitions"
    assert not [s for s in Store(tmp_path / "s.zarr").manifest(DATASET) if s.startswith("states")]


def test_bad_descriptions_stop_at_their_stage_with_the_store_unchanged(built, world, tmp_path):
    root, _, _ = built
    bad = tmp_path / "descriptors.json"
    body = json.loads(world.descriptors_file.read_text())
    task = next(iter(body))
    step = next(iter(body[task]))
    body[task][step]["before"] = ["only one"]
    bad.write_text(json.dumps(body))
    states = StatesConfig(DATASET, bad, features=world.state_features_file, name="other")
    config = replace(sim_config(world), states=states)
    before = snapshot(root)
    with pytest.raises(InputError, match=re.escape(f"{bad} [")):
        build(Store(root), config, say=lambda _: None)
    assert snapshot(root) == before


def test_the_windows_command_builds_the_transitions_itself(built, world):
    root, _, _ = built
    args = ["windows", "--dataset", DATASET, "--setting", "pdpp", "--T", "3", "--store", str(root)]
    out = CliRunner().invoke(main, [*args, "--text-encoder", "sim"])
    assert out.exit_code == 0, out.output
    assert re.search(r"windows_pdpp_T3: \d+ windows \(written\)", out.output)
    last = out.output.strip().splitlines()[-1]
    assert last.startswith("transitions: ") and last.endswith(" self-loops (up to date)")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"horizons": (3, 7)}, "T=7 is not supported"),
        ({"settings": ("fmb",)}, "setting 'fmb'"),
        ({"text": TextConfig("coin", "minilm")}, "TextConfig is for 'coin'"),
    ],
)
def test_a_build_config_is_checked_when_made(world, change, message):
    with pytest.raises(ValueError, match=message):
        replace(sim_config(world), **change)


# -- prepare: fetch + build, on the loopback CrossTask archive ------------------------------------


def descriptions(store: Store, folder: Path) -> list[str]:
    """SCHEMA-format files for the store's task-steps (descriptors, features [R, 6, 8], indices),
    laid out as SCHEMA releases CrossTask's; the ``prepare --states-*`` arguments."""
    tasks = {t["task_index"]: t["name"] for t in store.read_table(DATASET, "tasks").to_pylist()}
    body: dict[str, dict] = {}
    order: dict[str, int] = {}
    for action in store.read_table(DATASET, "actions").to_pylist():
        for task in action["task_index"]:
            step = action["description"]
            texts = {"description": step, "before": [f"before {step}"] * 3}
            body.setdefault(tasks[task], {})[step] = {**texts, "after": [f"after {step}"] * 3}
            order[f"{tasks[task]}_{step}"] = len(order) + 1
    folder.mkdir()
    rows = np.random.default_rng(0).standard_normal((len(order), 6, 8)).astype(np.float16)
    (folder / "descriptors.json").write_text(json.dumps(body))
    np.save(folder / "features.npy", rows)
    (folder / "indices.json").write_text(json.dumps({"action_idx": order, "task_idx": {}}))
    return [
        "--states-from", str(folder / "descriptors.json"),
        "--states-features", str(folder / "features.npy"),
        "--states-indices", str(folder / "indices.json"), "--states-name", "clip",
    ]  # fmt: skip


@pytest.fixture(scope="module")
def loopback(tmp_path_factory, simulated_features):
    """The CrossTask fixture's two archives on a loopback server (as ``test_prepare`` serves)."""
    from test_fetch_server import Loopback
    from test_prepare import RELEASE, zip_dir

    if not RELEASE.is_dir():
        pytest.skip("no shared fixtures")
    work = tmp_path_factory.mktemp("loopback")
    features = simulated_features(work / "processed_data", list(RELEASE.glob("annotations/*.csv")))
    with Loopback() as server:
        for name, root, arc, method in (
            ("crosstask_release.zip", RELEASE, "crosstask_release", zipfile.ZIP_DEFLATED),
            ("CrossTask_s3d.zip", features, "processed_data", zipfile.ZIP_STORED),
        ):
            server.files[name] = zip_dir(work / name, root, arc, method).read_bytes()
        yield server, work


@pytest.fixture(scope="module")
def prepared(loopback):
    """``clad-data prepare crosstask --setting kepp --T 3``, then again with SCHEMA's files."""
    server, work = loopback
    store = str(work / "s.zarr")
    args = [
        "prepare", DATASET, "--raw-dir", str(work / "raw"), "--store", store, "--setting", "kepp",
        "--T", "3", "--text-encoder", "import", "--text-embeddings", str(FIXTURES / "act_lang_emb.npz"),
        "--mirror", server.base, "--no-progress", "--workers", "2",
    ]  # fmt: skip
    first = CliRunner().invoke(main, args)
    assert first.exit_code == 0, first.output
    described = CliRunner().invoke(main, [*args, *descriptions(Store(store), work / "schema")])
    assert described.exit_code == 0, described.output
    return store, first.output, described.output


@pytest.mark.slow
def test_prepare_gives_kepps_graph_and_adds_states_when_given(prepared):
    store, first, described = prepared
    # KEPP's graph counts the train videos that have windows (on the real release its 755 pairs,
    # tests/pipeline/test_kepp_graph.py); the loopback's features have simulated lengths
    assert "[transitions] transitions: 751 pairs, 88 self-loops (written, " in first
    assert Store(store).manifest(DATASET)["transitions"]["params"]["videos"] == "kept"
    assert "[states" not in first
    staged = [line for line in described.splitlines() if line.startswith("[")]
    assert [line.split("] ")[0] for line in staged if "(written, " in line] == ["[states clip"]
    assert "states/clip: 105 actions x 6 x 8 from 133 task-steps (vocabulary merged" in described
    assert Store(store).group(DATASET, mode="r")["states/clip"].shape == (105, 6, 8)


@pytest.mark.slow
@pytest.mark.parametrize("method", PLANNERS)
def test_every_planner_trains_on_a_prepared_store(prepared, method, tmp_path):
    from clad.commands.train import train

    store, _, _ = prepared
    args = [
        "--store", store, "--dataset", DATASET, "--setting", "kepp", "--T", "3",
        "--method", method, "--preset", "tiny", "--device", "cpu", "--out", str(tmp_path / method),
    ]  # fmt: skip
    if method == "schema":  # its descriptions; epochs of batch 8 over ~11k windows would be long
        args += ["--set", "model.schema.states=clip", "--set", "train.batch_size=512"]
    result = CliRunner().invoke(train, args)
    assert result.exit_code == 0, result.output
    assert (tmp_path / method / "checkpoints" / "last.pt").is_file()
