"""The states stage: SCHEMA's descriptor files (built here in its released layout) into the store.

The hand-made files follow ``docs/planners/schema.md``: a descriptors JSON (task ->
step -> description, 3 "before", 3 "after"), a float16 features ``.npy`` [R, 6, D] and, for
CrossTask, an index ``{"action_idx": {"<Task name>_<step name>": 1-based row}}``.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.encoders.text.base import MiniLMEncoder, TextConfig
from pipeline.files.descriptors import read_descriptors
from pipeline.simulate.crosstask import SimulateConfig, simulate
from pipeline.store import Store
from schemas import layout
from schemas.staleness import stale_links

DATA = Path(__file__).parents[1] / "data" / "ingest"
FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "crosstask"
# the small COIN store: tasks MakeTea (boil water, pour water), FixBike (remove wheel, patch
# tube); action 2 is annotated in no video (no name, no task)
COIN_STEPS = {"Make Tea": ["boil water", "pour water"], "Fix Bike": ["remove wheel", "patch tube"]}


def run(*args: str):
    return CliRunner().invoke(main, list(args))


def ingest(dataset: str, raw: Path, store: Path, *extra: str) -> None:
    result = run("ingest", dataset, "--raw", str(raw), "--store", str(store), *extra)
    assert result.exit_code == 0, result.output


def entry(task: str, step: str) -> dict:
    return {
        "description": f"{step} for {task}",
        "before": [f"{step} before {i}" for i in range(3)],
        "after": [f"{step} after {i}" for i in range(3)],
    }


def write_files(folder: Path, steps: dict[str, list[str]], rows: np.ndarray, order=None):
    """descriptors.json, features.npy (float16) and, with ``order`` (task-step -> 1-based row),
    indices.json, as SCHEMA releases them."""
    folder.mkdir(parents=True, exist_ok=True)
    descriptors = {task: {s: entry(task, s) for s in names} for task, names in steps.items()}
    (folder / "descriptors.json").write_text(json.dumps(descriptors, indent=4))
    np.save(folder / "features.npy", rows.astype(np.float16))
    if order is not None:
        (folder / "indices.json").write_text(json.dumps({"action_idx": order, "task_idx": {}}))
    return folder / "descriptors.json", folder / "features.npy", folder / "indices.json"


def snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def one_line_error(result) -> str:
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture
def coin(tmp_path: Path) -> tuple[Path, np.ndarray, tuple[Path, Path, Path]]:
    store = tmp_path / "s.zarr"
    ingest("coin", DATA / "coin" / "COIN.json", store, "--split", "official")
    rows = np.random.default_rng(0).standard_normal((5, 6, 8))
    return store, rows, write_files(tmp_path / "schema", COIN_STEPS, rows)


def states(store: Path, descriptors: Path, *extra: str, dataset: str = "coin"):
    return run(
        "states", "--dataset", dataset, "--from", str(descriptors), *extra, "--store", str(store)
    )


def test_released_layout_in_action_order(coin):
    store_dir, rows, (descriptors, features, _) = coin
    result = states(store_dir, descriptors, "--features", str(features), "--name", "clip")
    assert result.exit_code == 0, result.output
    assert "states/clip: 5 actions x 6 x 8 from 4 task-steps (vocabulary per-task" in result.output
    store = Store(store_dir)
    array = store.group("coin", mode="r")[layout.states_array("clip")]
    # float16 rows stored as float32, unchanged; the unnamed action 2 keeps its row
    np.testing.assert_array_equal(array[:], rows.astype(np.float16).astype(np.float32))
    assert array.attrs["encoder"] == "import" and array.attrs["rows"] == "0-2 before, 3-5 after"
    table = store.read_table("coin", layout.states_table("clip")).to_pylist()
    assert len(table) == 4 * 7 and {r["action_index"] for r in table} == {0, 1, 3, 4}
    assert table[:2] == [
        {"action_index": 0, "task_index": 0, "kind": "description", "position": 0,
         "text": "boil water for Make Tea"},
        {"action_index": 0, "task_index": 0, "kind": "before", "position": 0,
         "text": "boil water before 0"},
    ]  # fmt: skip
    record = store.manifest("coin")["states:clip"]
    assert record["params"]["vocabulary"] == "per-task" and record["upstream"]["ingest"]
    assert record["report"]["unnamed"] == [2] and record["report"]["task_steps"] == 4
    assert run("transitions", "--dataset", "coin", "--store", str(store_dir)).exit_code == 0
    result = run("validate", "--store", str(store_dir))
    assert result.exit_code == 0, result.output


def test_names_match_across_spellings_and_the_prompts_are_schemas(tmp_path):
    """COIN's JSON spells the class AssembleDesktopPC as "Assemble Desktop P C"."""
    body = {"description": "d", "before": ["b0", "b1", "b2"], "after": ["a0", "a1", "a2"]}
    path = tmp_path / "descriptors.json"
    path.write_text(json.dumps({"Assemble Desktop P C": {"Install the Fan": body}}))
    found = read_descriptors(path)
    assert list(found) == [("assembledesktoppc", "installthefan")]
    prompts = found["assembledesktoppc", "installthefan"].prompts()
    assert prompts == ["before b0", "before b1", "before b2", "after a0", "after a1", "after a2"]


def _pickled(path: Path) -> None:
    np.save(path, np.array({"rows": np.zeros((5, 6, 8))}, dtype=object), allow_pickle=True)


BAD = {
    "shape": (lambda f: np.save(f, np.zeros((5, 5, 8), np.float16)), "[features]: expected float [A, 6, D], got float16 [5, 5, 8]"),
    "nan": (lambda f: np.save(f, np.full((5, 6, 8), np.nan, np.float16)), "[features]: non-finite values (first in row 0)"),
    "count": (lambda f: np.save(f, np.zeros((4, 6, 8), np.float16)), "[features]: 4 rows for the store's 5 actions"),
    "object npy": (_pickled, "[header]: an object array (a pickle) is refused here"),
    "pickle": (lambda f: f.write_bytes(pickle.dumps([1])), "not a .npy or .npz file (pickles are not accepted here)"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_features_file_is_one_line_and_leaves_the_store_unchanged(coin, case):
    store_dir, _, (descriptors, features, _) = coin
    write, message = BAD[case]
    write(features)
    before = snapshot(store_dir)
    line = one_line_error(states(store_dir, descriptors, "--features", str(features)))
    assert line.startswith(f"Error: {features}") and message in line, line
    assert snapshot(store_dir) == before


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["Fix Bike"].pop("remove wheel"), "[key 'FixBike_remove wheel']: no entry for action 3"),
        (lambda d: d["Make Tea"]["pour water"]["after"].pop(), "[key 'Make Tea.pour water.after']: 2 descriptions, expected 3"),
        (lambda d: d["Make Tea"]["boil water"].update(before="x"), "[key 'Make Tea.boil water.before']: expected list, got str"),
    ],
)  # fmt: skip
def test_a_bad_descriptors_file_is_one_line_naming_the_key(coin, edit, message):
    store_dir, _, (descriptors, features, _) = coin
    body = json.loads(descriptors.read_text())
    edit(body)
    descriptors.write_text(json.dumps(body))
    before = snapshot(store_dir)
    line = one_line_error(states(store_dir, descriptors, "--features", str(features)))
    assert line.startswith(f"Error: {descriptors} ") and message in line, line
    assert snapshot(store_dir) == before


def _small_crosstask(tmp_path: Path, *extra: str) -> Path:
    store = tmp_path / "s.zarr"
    split = DATA / "crosstask_split.txt"
    ingest("crosstask", DATA / "crosstask", store, "--split", str(split), *extra)
    return store


SMALL_STEPS = {"Make Tea": ["pour water", "stir", "cut lemon"], "Make Lemonade": ["cut lemon", "pour water"]}  # fmt: skip
SMALL_ROWS = {"Make Tea_pour water": 3, "Make Tea_stir": 1, "Make Tea_cut lemon": 5,
              "Make Lemonade_cut lemon": 2, "Make Lemonade_pour water": 4}  # fmt: skip


def test_merged_actions_average_their_task_steps_and_per_task_is_refused(tmp_path):
    store_dir = _small_crosstask(tmp_path)  # 3 actions: pour water, stir, cut lemon
    rows = np.arange(5 * 6 * 2, dtype=np.float64).reshape(5, 6, 2)
    descriptors, features, indices = write_files(tmp_path / "f", SMALL_STEPS, rows, SMALL_ROWS)
    args = ("--features", str(features), "--indices", str(indices))
    before = snapshot(store_dir)
    line = one_line_error(
        states(store_dir, descriptors, *args, "--vocabulary", "per-task", dataset="crosstask")
    )
    assert "per-task [vocabulary]: the store merges task-steps (2 of its 3 actions" in line
    line = one_line_error(
        states(store_dir, descriptors, "--features", str(features), dataset="crosstask")
    )
    assert "5 rows for the store's 3 actions" in line and "need --indices" in line
    assert snapshot(store_dir) == before
    result = states(store_dir, descriptors, *args, dataset="crosstask")
    assert "(vocabulary merged: 2 actions of several" in result.output, result.output
    array = Store(store_dir).group("crosstask", mode="r")[layout.states_array("import")][:]
    np.testing.assert_array_equal(array[0], (rows[2] + rows[3]) / 2)  # pour water: rows 3, 4
    np.testing.assert_array_equal(array[1], rows[0])  # stir: row 1
    np.testing.assert_array_equal(array[2], (rows[4] + rows[1]) / 2)  # cut lemon: rows 5, 2
    table = Store(store_dir).read_table("crosstask", layout.states_table("import"))
    assert table.num_rows == 5 * 7  # every task-step's texts kept


def test_an_index_without_a_store_task_step_is_one_line(tmp_path):
    store_dir = _small_crosstask(tmp_path)
    order = {k: v for k, v in SMALL_ROWS.items() if k != "Make Tea_stir"} | {"Make Tea_boil": 1}
    descriptors, features, indices = write_files(
        tmp_path / "f", SMALL_STEPS, np.zeros((5, 6, 2)), order
    )
    before = snapshot(store_dir)
    args = ("--features", str(features), "--indices", str(indices))
    line = one_line_error(states(store_dir, descriptors, *args, dataset="crosstask"))
    assert line.endswith("[key 'action_idx.Make Tea_stir']: no row for action 1 of the store")
    assert snapshot(store_dir) == before


def test_rerun_is_up_to_date_and_a_reingest_makes_it_stale(tmp_path):
    store_dir = _small_crosstask(tmp_path)
    descriptors, features, indices = write_files(
        tmp_path / "f", SMALL_STEPS, np.ones((5, 6, 2)), SMALL_ROWS
    )
    args = ("--features", str(features), "--indices", str(indices))
    assert "; written)" in states(store_dir, descriptors, *args, dataset="crosstask").output
    before = snapshot(store_dir)
    assert "; up to date)" in states(store_dir, descriptors, *args, dataset="crosstask").output
    assert snapshot(store_dir) == before
    ingest("crosstask", DATA / "crosstask", store_dir, "--split", "random:0.5:1")
    (link,) = stale_links(Store(store_dir).manifest("crosstask"), "states:import")
    assert link.upstream == "ingest"
    assert "; written)" in states(store_dir, descriptors, *args, dataset="crosstask").output
    assert not stale_links(Store(store_dir).manifest("crosstask"), "states:import")


@pytest.mark.skipif(not FIXTURES.is_dir(), reason="needs ../shared/fixtures")
def test_the_real_crosstask_133_task_steps_average_onto_the_merged_105(tmp_path):
    release = FIXTURES / "crosstask_release"
    records = [
        r.split("\n") for r in (release / "tasks_primary.txt").read_text().strip().split("\n\n")
    ]
    steps = {r[1]: r[4].split(",") for r in records}
    labels = [f"{r[1]}_{s}" for r in records for s in r[4].split(",")]
    oracle = json.loads((FIXTURES / "pdpp_split" / "actions_one_hot.json").read_text())
    action = [oracle[f"{r[0]}_{n}"] for r in records for n in range(1, len(r[4].split(",")) + 1)]
    assert len(labels) == 133 and len(set(action)) == 105
    rng = np.random.default_rng(1)
    rows = rng.standard_normal((133, 6, 4)).astype(np.float16)
    row_of = rng.permutation(133)  # task-step i is row row_of[i], as in SCHEMA's own order
    order = {label: int(r) + 1 for label, r in zip(labels, row_of, strict=True)}
    descriptors, features, indices = write_files(tmp_path / "f", steps, rows, order)
    args = ("--features", str(features), "--indices", str(indices))

    merged = tmp_path / "merged.zarr"
    ingest("crosstask", release, merged)
    result = states(merged, descriptors, *args, dataset="crosstask")
    assert "105 actions x 6 x 4 from 133 task-steps (vocabulary merged: 11 actions" in result.output
    array = Store(merged).group("crosstask", mode="r")[layout.states_array("import")][:]
    per_step = rows[row_of].astype(np.float64)
    for a in range(105):
        expected = per_step[[i for i, b in enumerate(action) if b == a]].mean(axis=0)
        np.testing.assert_allclose(array[a], expected, rtol=1e-6, atol=1e-6)

    per_task = tmp_path / "per_task.zarr"
    ingest("crosstask", release, per_task, "--vocabulary", "per-task")
    result = states(per_task, descriptors, *args, "--vocabulary", "per-task", dataset="crosstask")
    assert "133 actions x 6 x 4 from 133 task-steps (vocabulary per-task: 0" in result.output
    array = Store(per_task).group("crosstask", mode="r")[layout.states_array("import")][:]
    np.testing.assert_array_equal(array, per_step.astype(np.float32))  # rows unchanged
    assert (
        Store(per_task).manifest("crosstask")["states:import"]["params"]["vocabulary"] == "per-task"
    )


def test_minilm_embeds_the_simulated_descriptions_as_schema_prefixes_them(tmp_path):
    sim = simulate(
        SimulateConfig(out=tmp_path / "sim", tasks=2, videos_per_task=3, dim=16, shared_steps=1)
    )
    store_dir = tmp_path / "s.zarr"
    ingest("crosstask", sim.release_dir, store_dir, "--split", str(sim.out / "split.txt"))
    result = states(store_dir, sim.descriptors_file, "--encoder", "minilm", dataset="crosstask")
    assert result.exit_code == 0, result.output
    store = Store(store_dir)
    array = store.group("crosstask", mode="r")[layout.states_array("minilm")][:]
    assert array.shape == (sim.n_actions, 6, 384) and np.isfinite(array).all()
    texts = store.read_table("crosstask", layout.states_table("minilm")).to_pylist()
    encoder = MiniLMEncoder(TextConfig("crosstask", encoder="minilm"))
    counts = np.bincount([r["action_index"] for r in texts], minlength=sim.n_actions) // 7
    for a in (int(np.argmax(counts)), int(np.argmin(counts))):  # the shared action, and another
        prompts = [
            f"{r['kind']} {r['text']}"
            for r in texts
            if r["action_index"] == a and r["kind"] != "description"
        ]
        expected = encoder.encode(prompts).reshape(counts[a], 6, 384).mean(axis=0)
        np.testing.assert_allclose(array[a], expected, atol=1e-5)
    assert counts.max() == 2 and counts.min() == 1

    args = ("--features", str(sim.state_features_file), "--indices", str(sim.state_indices_file))
    result = states(store_dir, sim.descriptors_file, *args, "--name", "sim", dataset="crosstask")
    assert (
        f"states/sim: {sim.n_actions} actions x 6 x 16 from {sim.n_task_steps} task-steps"
        in result.output
    )
