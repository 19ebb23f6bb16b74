"""The simulated release: determinism, layout, statistics, grammar adherence, alignment."""

from __future__ import annotations

import json
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.simulate.crosstask import SimulateConfig, simulate
from pipeline.simulate.world import build_world, state_descriptions
from schemas import InputError

TINY = {"tasks": 2, "videos_per_task": 3, "dim": 16}


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Default difficulty and dimension, fewer videos (a second or two)."""
    out = tmp_path_factory.mktemp("sim") / "release"
    simulate(SimulateConfig(out=out, videos_per_task=12))
    return out


def _read(release: Path) -> tuple[list[dict], list[str], list[tuple[int, str, list[list[float]]]]]:
    """Tasks from simulation.json, actions, and per video (task index, video id, rows)."""
    record = json.loads((release / "simulation.json").read_text())
    tasks, raw = record["tasks"], release / "crosstask_release"
    index = {t["key"]: i for i, t in enumerate(tasks)}
    videos = []
    for line in (raw / "videos.csv").read_text().splitlines():
        key, vid, _ = line.split(",")
        rows = (raw / "annotations" / f"{key}_{vid}.csv").read_text().split()
        videos.append((index[key], vid, [[float(x) for x in r.split(",")] for r in rows]))
    return tasks, record["actions"], videos


def follows_grammar(steps: list[int], optional: list[bool]) -> bool:
    """Steps (1-based) = the grammar with optional steps left out, disjoint adjacent swaps,
    and immediate repeats."""
    collapsed = [s for i, s in enumerate(steps) if i == 0 or s != steps[i - 1]]
    ordered = sorted(collapsed)
    required = {i + 1 for i, opt in enumerate(optional) if not opt}
    if len(set(collapsed)) != len(collapsed) or not required <= set(collapsed):
        return False
    i = 0
    while i < len(collapsed):
        if collapsed[i] == ordered[i]:
            i += 1
        elif i + 1 < len(collapsed) and (collapsed[i], collapsed[i + 1]) == (
            ordered[i + 1],
            ordered[i],
        ):
            i += 2
        else:
            return False
    return True


def test_grammar_checker_rejects_what_the_grammar_cannot_make() -> None:
    assert follows_grammar([1, 3, 2, 2, 4], [False, False, False, False])
    assert not follows_grammar([3, 1, 2], [False, False, False])  # a rotation, not a swap
    assert not follows_grammar([1, 2, 1], [False, False])  # a repeat that is not immediate
    assert not follows_grammar([1, 3], [False, False, False])  # a required step left out


def test_same_seed_gives_byte_identical_files(tmp_path: Path) -> None:
    first = simulate(SimulateConfig(out=tmp_path / "a", seed=3, **TINY))
    simulate(SimulateConfig(out=tmp_path / "b", seed=3, **TINY))
    simulate(SimulateConfig(out=tmp_path / "c", seed=4, **TINY))
    a, b, c = (_files(tmp_path / name) for name in "abc")
    # + SCHEMA's three descriptor files and its three CrossTask lists (schema/)
    assert len(a) == 2 * 3 * 2 + 6 + 3 + 3 and a == b
    assert {"descriptors_sim.json", "state_prompt_features_sim.npy"} < set(a)
    assert a != c
    assert first.n_videos == 6 and sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]


def test_schemas_lists_leave_some_videos_out_as_plates_do(release: Path) -> None:
    from pipeline.sources.peer_lists import plate_lists, schema_action_order

    lists, _ = plate_lists(release / "crosstask_release")
    videos = release.joinpath("crosstask_release", "videos.csv").read_text().splitlines()
    stems = {f"{line.split(',')[0]}_{line.split(',')[1]}" for line in videos}
    train, test = set(lists["train"]), set(lists["test"])
    assert not train & test and train | test < stems  # 72 videos: 6 left out, 12 test
    assert (len(stems - train - test), len(test)) == (6, 12)
    index = json.loads(release.joinpath("state_indices_sim.json").read_text())["action_idx"]
    order, _ = schema_action_order(release / "crosstask_release", list(index))
    assert order == [i - 1 for i in index.values()]


def test_layout_matches_the_crosstask_release(release: Path) -> None:
    raw = release / "crosstask_release"
    records = raw.joinpath("tasks_primary.txt").read_text().strip().split("\n\n")
    assert len(records) == 6
    for record in records:
        key, name, url, count, steps = record.split("\n")
        assert key.isdigit() and url.startswith("https://") and int(count) == len(steps.split(","))
    videos = raw.joinpath("videos.csv").read_text().splitlines()
    val = raw.joinpath("videos_val.csv").read_text().splitlines()
    assert len(videos) == 72 and set(val) < set(videos) and len(val) == 6 * 2
    split = [line.split(",") for line in release.joinpath("split.txt").read_text().splitlines()[1:]]
    assert len(split) == 72 and sum(s == "test" for _, s in split) == 6 * 4
    key, vid = videos[0].split(",")[:2]
    # read as PDPP's and SCHEMA's loaders read the released files: a dict straight from np.load
    data = np.load(release / "processed_data" / f"{key}_{vid}.npy", allow_pickle=True)
    assert isinstance(data, dict) and list(data) == ["frames_features"]
    frames = data["frames_features"]
    assert frames.dtype == np.float32 and frames.shape[1] == 512
    last_end = float(
        raw.joinpath("annotations", f"{key}_{vid}.csv").read_text().split()[-1].split(",")[2]
    )
    assert frames.shape[0] >= np.ceil(last_end) + 1


def test_text_embeddings_follow_the_merged_vocabulary(release: Path) -> None:
    tasks, actions, _ = _read(release)
    order = list(dict.fromkeys(step for task in tasks for step in task["steps"]))
    assert actions == order
    assert len(actions) < sum(len(t["steps"]) for t in tasks)  # shared steps were merged
    with np.load(release / "act_lang_emb.npz") as text:
        assert text["ids"].tolist() == list(range(1, len(actions) + 1))
        assert text["emb"].shape == (len(actions), 512) and text["emb"].dtype == np.float32


def test_videos_follow_their_grammar_within_the_length_range(release: Path) -> None:
    tasks, _, videos = _read(release)
    lengths = [len(rows) for _, _, rows in videos]
    assert min(lengths) >= 4 and max(lengths) <= 9 and max(lengths) > min(lengths)
    repeats = swaps = skips = 0
    for task, _, rows in videos:
        steps = [int(r[0]) for r in rows]
        assert follows_grammar(steps, tasks[task]["optional"]), (task, steps)
        assert all(a < b for _, a, b in rows) and all(r[2] <= n[1] for r, n in pairwise(rows))
        collapsed = [s for i, s in enumerate(steps) if i == 0 or s != steps[i - 1]]
        repeats += len(collapsed) < len(steps)
        swaps += collapsed != sorted(collapsed)
        skips += len(collapsed) < len(tasks[task]["steps"])
    assert repeats and swaps and skips  # the grammar's variations all occur


def test_nearest_text_recognises_steps_far_above_chance(release: Path) -> None:
    tasks, actions, videos = _read(release)
    with np.load(release / "act_lang_emb.npz") as text:
        emb = text["emb"] / np.linalg.norm(text["emb"], axis=1, keepdims=True)
    hits = total = 0
    for task, vid, rows in videos:
        path = release / "processed_data" / f"{tasks[task]['key']}_{vid}.npy"
        frames = np.load(path, allow_pickle=True)["frames_features"]
        for step, start, end in rows:
            inside = [i for i in range(len(frames)) if start <= i + 0.5 < end]
            guess = np.argmax(frames[inside] @ emb.T, axis=1)
            hits += int(np.sum(guess == actions.index(tasks[task]["steps"][int(step) - 1])))
            total += len(inside)
    chance = 1 / len(actions)
    assert hits / total > max(0.5, 10 * chance)


def test_descriptor_files_are_in_schemas_released_layout(release: Path) -> None:
    tasks, _, _ = _read(release)
    descriptors = json.loads((release / "descriptors_sim.json").read_text())
    assert list(descriptors) == [t["name"] for t in tasks]
    labels = []
    for task in tasks:
        assert list(descriptors[task["name"]]) == task["steps"]  # grammar order
        for step, entry in descriptors[task["name"]].items():
            assert set(entry) == {"description", "before", "after"}
            assert len(entry["before"]) == len(entry["after"]) == 3
            labels.append(f"{task['name']}_{step}")
    index = json.loads((release / "state_indices_sim.json").read_text())
    assert index["action_idx"] == {label: i + 1 for i, label in enumerate(labels)}
    features = np.load(release / "state_prompt_features_sim.npy")  # a plain array, no pickle
    assert features.dtype == np.float16 and features.shape == (len(labels), 6, 512)


def test_state_descriptions_say_and_embed_the_grammar_state(tmp_path: Path) -> None:
    """Without noise, "after" minus "before" is the step's effect on the state, and the state
    before a step is the one after the step before it (the world's cumulative state)."""
    config = SimulateConfig(out=tmp_path, text_noise=0.0, **TINY)
    world = build_world(config, np.random.default_rng(0))
    states = state_descriptions(config, world, np.random.default_rng(1))
    features = states.features.astype(np.float64)
    named = total = 0
    for t, task in enumerate(world.tasks):
        scale = config.state_weight / np.sqrt(len(task.steps))
        state = np.zeros(config.dim)
        for i, step in enumerate(task.steps):
            a = world.action_of(t, i)
            row = features[states.rows[f"{task.name}_{step}"] - 1]
            look = config.step_weight * world.appearance[a]
            np.testing.assert_allclose(row[:3], np.tile(look + state, (3, 1)), atol=2e-3)
            state = state + scale * world.effect[a]
            np.testing.assert_allclose(row[3:], np.tile(look + state, (3, 1)), atol=2e-3)
            before = states.descriptors[task.name][step]["before"]
            assert before[0].startswith(f"'{step}' ")
            if i:
                named += before[1].startswith(f"'{task.steps[i - 1]}' ")
                total += 1
    assert named / total > 0.7  # the previous step, but for the language model's slips


def test_bad_settings_and_an_occupied_out_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="steps_per_video"):
        SimulateConfig(out=tmp_path, steps_per_video=(5, 3))
    with pytest.raises(ValueError, match="p_skip"):
        SimulateConfig(out=tmp_path, p_skip=1.0)
    with pytest.raises(ValueError, match="shared_steps"):
        SimulateConfig(out=tmp_path, tasks=1, shared_steps=1)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="out"):
        simulate(SimulateConfig(out=tmp_path / "taken", **TINY))
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["keep.txt", "taken"]


def test_cli_writes_the_release_and_refuses_bad_options(tmp_path: Path) -> None:
    runner = CliRunner()
    args = ["simulate", "--out", str(tmp_path / "sim"), "--tasks", "2", "--videos-per-task", "2"]
    result = runner.invoke(main, [*args, "--dim", "8", "--steps-per-video", "4", "8"])
    assert result.exit_code == 0, result.output
    assert "2 tasks" in result.output
    assert len(list((tmp_path / "sim" / "processed_data").glob("*.npy"))) == 4
    assert json.loads((tmp_path / "sim" / "simulation.json").read_text())["config"]["dim"] == 8
    again = runner.invoke(main, args)
    assert (
        again.exit_code == 1 and "--overwrite" in again.output and "Traceback" not in again.output
    )
    bad = runner.invoke(main, [*args, "--overwrite", "--tasks", "99"])
    assert bad.exit_code == 2 and "tasks" in bad.output


def test_release_goes_through_ingest_features_text_and_windows(tmp_path: Path) -> None:
    from pipeline.store import Store

    sim = tmp_path / "sim"
    simulate(SimulateConfig(out=sim, tasks=3, videos_per_task=4, dim=32))
    store_url = (tmp_path / "s.zarr").as_uri()  # every stage takes an fsspec URL
    runner = CliRunner()
    commands = [
        ["ingest", "crosstask", "--raw", str(sim / "crosstask_release"), "--split", str(sim / "split.txt")],
        ["features", "import", "--dataset", "crosstask", "--from", str(sim / "processed_data"), "--workers", "1"],
        ["text", "--dataset", "crosstask", "--encoder", "import", "--name", "sim", "--embeddings", str(sim / "act_lang_emb.npz")],
        ["windows", "--dataset", "crosstask", "--setting", "kepp", "--T", "3-4", "--text-encoder", "sim"],
        ["validate"],
        ["info"],
    ]  # fmt: skip
    for args in commands:
        result = runner.invoke(main, [*args, "--store", store_url])
        assert result.exit_code == 0, (args[0], result.output)
    info = result.output
    assert (tmp_path / "s.zarr" / "crosstask" / "manifest.json").is_file()  # the URL's directory

    store = Store(store_url)
    tasks, actions, videos = _read(sim)
    assert store.read_table("crosstask", "actions").column("description").to_pylist() == actions
    table = store.read_table("crosstask", "videos").to_pylist()  # in the reader's own order
    stem = {vid: f"{tasks[t]['key']}_{vid}" for t, vid, _ in videos}
    assert sorted(row["video_id"] for row in table) == sorted(stem)
    test = {
        line.split(",")[0]
        for line in (sim / "split.txt").read_text().splitlines()
        if "test" in line
    }
    assert all(
        row["split"] == ("test" if stem[row["video_id"]] in test else "train") for row in table
    )
    group = store.group("crosstask", mode="r")
    paths = [sim / "processed_data" / f"{stem[row['video_id']]}.npy" for row in table]
    frames = [np.load(p, allow_pickle=True)["frames_features"] for p in paths]
    np.testing.assert_array_equal(group["features"][:], np.concatenate(frames))
    n_frames, n_actions = sum(len(f) for f in frames), len(actions)
    assert f"features             {n_frames} x 32 float32  12/12 videos with features" in info
    assert f"text/sim             {n_actions} x 32 float32  encoder import" in info
    assert (
        f"from: {sim / 'crosstask_release'}" in info and f"from: {sim / 'processed_data'}" in info
    )
    assert "built on: windows:kepp_T4, features, text:sim" in info
    with np.load(sim / "act_lang_emb.npz") as text:
        np.testing.assert_array_equal(group["text/sim"][:], text["emb"])
    for horizon in (3, 4):
        expected = sum(max(len(rows), horizon) - horizon + 1 for _, _, rows in videos)
        windows = store.read_table("crosstask", f"windows_kepp_T{horizon}")
        assert windows.num_rows == expected == group[f"windows/kepp_T{horizon}/obs"].shape[0]
        assert f"windows/kepp_T{horizon}/obs  {expected} x 2 x 96 float32" in info
