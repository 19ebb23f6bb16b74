"""The ``schema`` setting end to end on a tiny release: released-format feature files imported,
windows built, and the window arrays holding SCHEMA's frame means (``np.mean`` of the frames
``t-1 .. t+1`` cut to the video), one D-wide vector per observation."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.curation import make_schema_windows, schema_step_frames
from pipeline.files.released import write_feature_file
from pipeline.store import Store

D = 4
# video -> (rows "step,start,end", n_frames): half-second times round to even; the last end of
# v1 is its last frame (o_g cut to two frames); v2's first start rounds to 0 (o_s cut to two);
# v3 has two steps (no window at T = 3); v4's last step ends past its features (window lost)
VIDEOS = {
    "v1": (["1,2.5,4.5", "2,5.2,7.5", "3,8.0,10.6"], 12),
    "v2": (["1,0.5,1.5", "3,2.0,3.5", "2,4.0,6.0", "1,6.5,9.0"], 20),
    "v3": (["1,1.0,2.0", "2,3.0,4.0"], 10),
    "v4": (["1,1.0,2.0", "2,3.0,4.0", "3,5.0,9.6"], 10),
}


@pytest.fixture
def release(tmp_path):
    raw = tmp_path / "release"
    (raw / "annotations").mkdir(parents=True)
    (raw / "tasks_primary.txt").write_text(
        "100\nMake Tea\nhttp://example.org/tea\n3\npour water,stir,cut lemon\n"
    )
    features = tmp_path / "processed_data"
    features.mkdir()
    rng = np.random.default_rng(0)
    frames = {}
    for vid, (rows, n) in VIDEOS.items():
        (raw / "annotations" / f"100_{vid}.csv").write_text("\n".join(rows) + "\n")
        frames[vid] = rng.standard_normal((n, D)).astype(np.float32)
        write_feature_file(features / f"100_{vid}.npy", frames[vid])
    split = tmp_path / "split.txt"
    split.write_text("100_v2,test\n")
    return raw, features, split, frames


def _run(args):
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    return result.output


def test_schema_windows_hold_schemas_frame_means(release, tmp_path):
    raw, features, split, frames = release
    url = str(tmp_path / "s.zarr")
    _run(["ingest", "crosstask", "--raw", str(raw), "--store", url, "--split", str(split)])
    _run(["features", "import", "--dataset", "crosstask", "--from", str(features), "--store", url])
    _run(["windows", "--dataset", "crosstask", "--setting", "schema", "--T", "3", "--store", url])
    store = Store(url)
    table = store.read_table("crosstask", "windows_schema_T3").to_pylist()
    assert [(r["video_id"], r["step_start"], r["step_end"]) for r in table] == [
        ("v1", [2, 5, 8], [4, 8, 11]),  # 2.5 -> 2, 4.5 -> 4, 7.5 -> 8, 10.6 -> 11
        ("v2", [0, 2, 4], [2, 4, 6]),
        ("v2", [2, 4, 6], [4, 6, 9]),
    ]
    assert [r["obs_goal_frames"] for r in table][0] == [10, 11]  # cut at the last frame
    assert table[1]["obs_start_frames"] == [0, 1]
    drops = store.read_table("crosstask", "windows_schema_T3_drops").to_pylist()
    assert {d["video_id"]: d["reason"] for d in drops} == {
        "v3": "too_few_steps",
        "v4": "steps_beyond_features",  # 9.6 -> 10, not < 10 frames
    }
    group = store.group("crosstask", mode="r")["windows/schema_T3"]
    assert group.attrs["m_frames"] == 1 and group.attrs["obs_dim"] == D
    obs = group["obs"][:]
    for w, row in enumerate(table):
        video = frames[row["video_id"]]
        for side, column in enumerate(("obs_start_frames", "obs_goal_frames")):
            listed = row[column]
            want = np.mean(video[listed[0] : listed[-1] + 1], axis=0)  # SCHEMA's own call
            np.testing.assert_array_equal(obs[w, side], want)


def test_rounding_is_half_even_or_truncation():
    starts, ends = np.array([0.5, 1.5, 2.5, 2.6]), np.array([3.5, 4.5, 4.49, 9.99])
    even = schema_step_frames(starts, ends, "half_even")
    assert even.start.tolist() == [0, 2, 2, 3] and even.end.tolist() == [4, 4, 4, 10]
    cut = schema_step_frames(starts, ends, "truncate")
    assert cut.start.tolist() == [0, 1, 2, 2] and cut.end.tolist() == [3, 4, 4, 9]
    with pytest.raises(ValueError, match="unknown rounding"):
        schema_step_frames(starts, ends, "ceil")


def test_one_window_past_the_features_goes_the_others_stay():
    # 4 steps, T = 2: windows (0,1), (1,2), (2,3); step 2 ends at frame 9 of a 9-frame video
    offsets = np.array([0, 4])
    starts, ends = np.array([0.0, 2.0, 4.0, 6.0]), np.array([1.0, 3.0, 9.0, 7.0])
    w = make_schema_windows(offsets, starts, ends, np.arange(4), np.array([9]), "truncate", 2)
    assert w.actions.tolist() == [[0, 1]] and w.dropped_windows == 2
    assert w.obs_start.tolist() == [[-1, 0, 1]] and w.obs_goal.tolist() == [[2, 3, 4]]
    assert w.drop_reason.tolist() == [""]
