"""FMB: the episode generator, the reader (run-length steps, 70/30 split) and its command."""

from __future__ import annotations

import json
import pickle
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.simulate.fmb import FmbGenerateConfig, generate_fmb
from pipeline.sources.base import IngestConfig
from pipeline.sources.fmb import Run, primitive_runs, read_metadata
from pipeline.stages.ingest import run_ingest
from pipeline.store import Store
from schemas import InputError

FIXTURE = Path(__file__).resolve().parents[3] / "shared" / "fixtures" / "fmb" / "fmb_metadata.json"


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fmb") / "raw"
    generate_fmb(FmbGenerateConfig(out, episodes=10, image_size=16, cameras=("side_1",)))
    return out


def _episode(path: Path) -> dict:
    return np.load(path, allow_pickle=True).item()  # our own generator's file


def test_run_length_segmentation():
    stream = ["grasp", "grasp", "move_up", "insert", "insert", "insert", "move_up"]
    assert primitive_runs(stream) == [
        Run("grasp", 0, 1), Run("move_up", 2, 2), Run("insert", 3, 5), Run("move_up", 6, 6),
    ]  # fmt: skip
    assert primitive_runs([]) == []


def test_packaged_metadata_is_the_fixture():
    if not FIXTURE.is_file():
        pytest.skip("shared fixtures absent")
    assert read_metadata() == json.loads(FIXTURE.read_text())


def test_generator_writes_the_release_keys_deterministically(tmp_path, raw):
    again = generate_fmb(FmbGenerateConfig(tmp_path / "b", episodes=10, image_size=16,
                                           cameras=("side_1",)))  # fmt: skip
    for rel in again.episodes:
        assert (raw / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    episode = _episode(raw / again.episodes[0])
    t = len(episode["primitive"])
    assert episode["obs/side_1"].shape == (t, 16, 16, 3) and episode["obs/side_1"].dtype == np.uint8
    assert episode["obs/side_1_depth"].shape == (t, 16, 16)
    release = {
        k for k in read_metadata()["raw_episode_npy_keys"] if not k.startswith("object_info")
    }
    present = {k for k in release if "side_2" not in k and "wrist" not in k}
    assert present <= set(episode) and "object_info" in episode
    assert episode["obs/q"].shape == (t, 7) and episode["obs/tcp_vel"].shape == (t, 6)
    assert set(episode["primitive"]) <= set(
        read_metadata()["all_primitive_strings_seen_by_builder"]
    )


def test_ingest_steps_are_the_primitive_runs(tmp_path, raw):
    store = Store(tmp_path / "s.zarr")
    run_ingest(store, IngestConfig("fmb", raw))
    videos = store.read_table("fmb", "videos").to_pylist()
    steps = store.read_table("fmb", "steps").to_pylist()
    actions = store.read_table("fmb", "actions").to_pylist()
    assert len(actions) == 7 and {v["fps"] for v in videos} == {10.0}
    assert store.table_metadata("fmb", "videos")["drop_rule"] == "none"
    keys = [a["keys"][0] for a in actions]
    for video in videos:
        stream = _episode(raw / video["source"])["primitive"]
        mine = [s for s in steps if s["video_id"] == video["video_id"]]
        runs = primitive_runs(list(stream))
        assert [keys[s["action_index"]] for s in mine] == [r.primitive for r in runs]
        assert [round(s["start_s"] * 10) for s in mine] == [r.first for r in runs]
        assert [round(s["end_s"] * 10) for s in mine] == [r.last for r in runs]
        assert video["duration_s"] == pytest.approx(len(stream) / 10)


def test_split_is_seeded_seventy_thirty_per_episode_type(tmp_path, raw):
    def splits(spec: str) -> dict[str, str]:
        store = Store(tmp_path / f"{spec.replace(':', '_')}.zarr")
        run_ingest(store, IngestConfig("fmb", raw, split=spec))
        return {v["video_id"]: v["split"] for v in store.read_table("fmb", "videos").to_pylist()}

    default = splits("pdpp")
    assert default == splits("random:0.7:0")  # the paper's protocol is a seeded 70/30
    assert default != splits("random:0.7:5")
    by_task = Counter((vid.rsplit("__", 1)[0], split) for vid, split in default.items())
    # 10 episodes over 3 types (4, 3, 3): round(0.7 n) of each type go to train
    assert sorted(by_task.items()) == [
        (("multi_object_manipulation__board_1", "test"), 1),
        (("multi_object_manipulation__board_1", "train"), 2),
        (("single_object_manipulation", "test"), 1),
        (("single_object_manipulation", "train"), 3),
        (("single_object_manipulation__insert_only", "test"), 1),
        (("single_object_manipulation__insert_only", "train"), 2),
    ]


def test_object_vocabulary_fills_the_templates(tmp_path, raw):
    store = Store(tmp_path / "s.zarr")
    run_ingest(store, IngestConfig("fmb", raw, options={"actions": "primitive_object"}))
    actions = store.read_table("fmb", "actions").to_pylist()
    grasps = [a for a in actions if a["keys"][0].startswith("grasp:")]
    assert len(grasps) >= 2 and all("{object}" not in a["description"] for a in actions)
    assert grasps[0]["description"] == f"Pick up the {grasps[0]['keys'][0][6:]} object."


def test_bad_episodes_name_the_file_and_field(tmp_path, raw):
    rel = next(raw.rglob("*.npy")).relative_to(raw)
    episode = _episode(raw / rel)
    episode["primitive"] = np.array([*episode["primitive"][:-1], "dance"])
    (tmp_path / "bad" / rel.parent).mkdir(parents=True)
    np.save(tmp_path / "bad" / rel, np.array(episode, dtype=object), allow_pickle=True)
    n = len(episode["primitive"]) - 1
    with pytest.raises(
        InputError, match=rf"\[primitive\]: unknown primitive 'dance' at timestep {n}"
    ):
        run_ingest(Store(tmp_path / "s.zarr"), IngestConfig("fmb", tmp_path / "bad"))
    (tmp_path / "bad" / rel).write_bytes(pickle.dumps({"primitive": Counter()}))
    with pytest.raises(InputError, match="refused to unpickle global collections.Counter"):
        run_ingest(Store(tmp_path / "s.zarr"), IngestConfig("fmb", tmp_path / "bad"))
    (tmp_path / "bad" / rel).write_bytes(pickle.dumps({"primitive": [b"\xff\xfe"]}))
    with pytest.raises(InputError, match=r"\[primitive\]: b'\\xff\\xfe' is not UTF-8 text"):
        run_ingest(Store(tmp_path / "s.zarr"), IngestConfig("fmb", tmp_path / "bad"))
    episode["primitive"] = episode["primitive"][:-1]
    episode["object_info"] = {"shape": np.array([], dtype=str)}  # no object: not an error
    np.save(tmp_path / "bad" / rel, np.array(episode, dtype=object), allow_pickle=True)
    assert run_ingest(Store(tmp_path / "ok.zarr"), IngestConfig("fmb", tmp_path / "bad"))
    assert not Store(tmp_path / "s.zarr").has_table("fmb", "videos")


def test_simulate_fmb_command(tmp_path):
    out = tmp_path / "raw"
    args = ["simulate-fmb", "--out", str(out), "--episodes", "3", "--image-size", "16"]
    result = CliRunner().invoke(main, [*args, "--camera", "wrist_1", "--no-depth"])
    assert result.exit_code == 0, result.output
    files = sorted(out.rglob("*.npy"))
    assert len(files) == 3 and "3 episodes" in result.output
    assert {k for k in _episode(files[0]) if k.startswith("obs/wrist")} == {"obs/wrist_1"}
    again = CliRunner().invoke(main, args)
    assert again.exit_code != 0 and "exists and is not empty" in again.output
    bad = CliRunner().invoke(main, [*args, "--overwrite", "--camera", "top"])
    assert bad.exit_code != 0 and "cameras ['top']" in bad.output


def test_fmb_windows_take_the_first_and_last_frame(tmp_path, raw):
    from pipeline.stages.windows import WindowsConfig, build_windows, seconds_to_frames

    frames = seconds_to_frames(np.array([0.7, 2.3]), np.array([10.0, 10.0]))
    assert np.ceil(frames).tolist() == [7, 23]  # 0.7 * 10 is 7.000000000000001 in floating point
    store = Store(tmp_path / "s.zarr")
    run_ingest(store, IngestConfig("fmb", raw))
    videos = store.read_table("fmb", "videos").to_pylist()
    runs = {
        v["video_id"]: primitive_runs(list(_episode(raw / v["source"])["primitive"]))
        for v in videos
    }
    lengths = tmp_path / "frames.json"
    lengths.write_text(json.dumps({v: r[-1].last + 1 for v, r in runs.items()}))
    build_windows(store, WindowsConfig("fmb", "fmb", 3, frames=lengths))
    windows = store.read_table("fmb", "windows_fmb_T3").to_pylist()
    assert len(windows) == sum(max(len(r) - 3 + 1, 1) for r in runs.values())
    for w in windows:
        spans = {(r.first, r.last) for r in runs[w["video_id"]]}
        assert set(zip(w["step_start"], w["step_end"], strict=True)) <= spans
        assert w["obs_start_frames"] == [w["step_start"][0]] * 3  # first frame of first action
        assert w["obs_goal_frames"] == [w["step_end"][-1]] * 3  # last frame of last action


@pytest.mark.slow
def test_generated_fmb_goes_through_ingest_encode_windows_train_eval(tmp_path, write_video):
    pytest.importorskip("efficientnet_lite_pytorch")
    pytest.importorskip("sentence_transformers")
    from clad.commands.evaluate import evaluate
    from clad.config import build_config
    from clad.training.loop import train

    store, raw = str(tmp_path / "s.zarr"), str(tmp_path / "raw")
    steps = [
        ["simulate-fmb", "--out", raw, "--episodes", "9", "--image-size", "16", "--camera",
         "side_1", "--no-depth"],
        ["ingest", "fmb", "--raw", raw, "--store", store],
        ["features", "encode", "--dataset", "fmb", "--from", raw, "--store", store,
         "--image-size", "32", "--device", "cpu"],
        ["text", "--dataset", "fmb", "--store", store],
        ["windows", "--dataset", "fmb", "--setting", "fmb", "--T", "3", "--store", store,
         "--text-encoder", "minilm"],
    ]  # fmt: skip
    for args in steps:
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, (args[0], result.output)
    obs = Store(store).group("fmb", mode="r")["windows/fmb_T3/obs"]
    assert obs.shape[1:] == (2, 3 * 1280)  # o_s, o_g: one frame repeated M = 3 times
    base = {
        "data": {"store": store, "dataset": "fmb", "setting": "fmb", "horizon": 3},
        "out_dir": str(tmp_path / "run"),
        "train": {"device": "cpu"},
    }
    train(build_config("tiny", None, (), base), report=lambda _: None)
    result = CliRunner().invoke(
        evaluate, ["--run", str(tmp_path / "run"), "--seeds", "1", "--device", "cpu",
                   "--out", str(tmp_path / "eval")],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert "fmb" in json.dumps(report)
    _plan_from_images(Store(store), tmp_path, write_video)


def _plan_from_images(store: Store, tmp_path: Path, write_video: Callable[..., None]) -> None:
    """clad-plan on PNG frames encodes them as the store's features stage did (size 32)."""
    from matplotlib.image import imsave

    from clad.commands.plan import plan as plan_command
    from clad.inference import TrainedPlanner

    video = store.read_table("fmb", "videos").to_pylist()[0]
    frames = np.load(Path(tmp_path / "raw") / video["source"], allow_pickle=True).item()
    imsave(tmp_path / "first.png", frames["obs/side_1"][0])
    imsave(tmp_path / "last.png", frames["obs/side_1"][-1])
    planner = TrainedPlanner.from_checkpoint(tmp_path / "run", device="cpu")
    assert planner.visual_encoder.name == "efficientnet-lite0"
    assert planner.visual_encoder.image_size == 32
    stored = store.group("fmb", mode="r")["features"][0]  # frame 0 of video 0
    obs = planner.observation(tmp_path / "first.png")  # one image held for M = 3 frames
    np.testing.assert_allclose(obs, np.tile(stored, 3), rtol=1e-4, atol=1e-4)
    write_video(tmp_path / "clip.mp4", np.concatenate([frames["obs/side_1"]] * 2), fps=10)
    held = planner.observation(tmp_path / "clip.mp4", "goal").reshape(3, -1)
    assert (held == held[0]).all()  # the fmb setting: the clip's last second held M times
    args = ["--run", str(tmp_path / "run"), "--start", str(tmp_path / "first.png"), "--goal",
            str(tmp_path / "last.png"), "--start-text", "grasp the peg", "--goal-text",
            "insert the peg", "--device", "cpu", "--json"]  # fmt: skip
    result = CliRunner().invoke(plan_command, args)
    assert result.exit_code == 0, result.output
    assert len(json.loads(result.stdout)["actions"]) == 3, repr(result.output)
