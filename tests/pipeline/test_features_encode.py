"""``features encode``: FMB episodes, image folders and videos through the import's writer."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")
pytest.importorskip("efficientnet_lite_pytorch")
pytest.importorskip("av")

from pipeline.cli import main  # noqa: E402
from pipeline.encoders.visual.base import EncoderOptions  # noqa: E402
from pipeline.encoders.visual.s3d import S3DVideo  # noqa: E402
from pipeline.simulate.fmb import FmbGenerateConfig, generate_fmb  # noqa: E402
from pipeline.sources.base import IngestConfig  # noqa: E402
from pipeline.stages import features_encode as encode_module  # noqa: E402
from pipeline.stages.features_encode import EncodeConfig, encode_features  # noqa: E402
from pipeline.stages.ingest import run_ingest  # noqa: E402
from pipeline.store import Store  # noqa: E402
from schemas import InputError  # noqa: E402

SMALL = EncoderOptions(device="cpu", image_size=32)


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fmb") / "raw"
    generate_fmb(FmbGenerateConfig(out, episodes=4, image_size=32, cameras=("side_1", "wrist_1"),
                                   depth=False, run_steps=(2, 3)))  # fmt: skip
    return out


def _ingested(tmp_path: Path, raw: Path) -> Store:
    store = Store(tmp_path / "s.zarr")
    run_ingest(store, IngestConfig("fmb", raw))
    return store


def _arrays(store: Store, dataset: str) -> tuple[np.ndarray, np.ndarray]:
    group = store.group(dataset, mode="r")
    return group["features"][:], group["offsets"][:]


def test_fmb_episodes_give_one_feature_per_timestep(tmp_path, raw):
    store = _ingested(tmp_path, raw)
    config = EncodeConfig("fmb", raw, options=SMALL, camera="wrist_1", batch_size=8)
    result = encode_features(store, config)
    features, offsets = _arrays(store, "fmb")
    videos = store.read_table("fmb", "videos").to_pylist()
    lengths = [
        len(np.load(raw / v["source"], allow_pickle=True).item()["primitive"]) for v in videos
    ]
    assert features.shape == (sum(lengths), 1280) and result.total_frames == sum(lengths)
    assert np.diff(offsets).tolist() == lengths == [v["n_frames"] for v in videos]
    # row offsets[i] + t is frame t of video i's wrist camera, encoded alone
    frames = np.load(raw / videos[2]["source"], allow_pickle=True).item()["obs/wrist_1"]
    alone = encode_module._encoder("efficientnet-lite0", SMALL).encode(frames[-2:])  # cached
    np.testing.assert_allclose(features[offsets[3] - 2 : offsets[3]], alone, rtol=1e-4, atol=1e-4)
    params = store.manifest("fmb")["features"]["params"]
    assert params["encoder"]["name"] == "efficientnet-lite0" and params["camera"] == "wrist_1"
    assert not (Path(store.path("fmb")) / ".encode").exists()  # the staging is cleaned up
    assert encode_features(store, config).skipped


def test_an_interrupted_run_reencodes_only_what_is_missing(tmp_path, raw, monkeypatch):
    store = _ingested(tmp_path, raw)
    config = EncodeConfig("fmb", raw, options=SMALL, videos_per_task=1, work_dir=tmp_path / "w")

    def crash(*args, **kwargs):
        raise KeyboardInterrupt  # as if the run died after encoding, before the import

    monkeypatch.setattr(encode_module, "import_features", crash)
    with pytest.raises(KeyboardInterrupt):
        encode_features(store, config)
    staged = sorted((tmp_path / "w").rglob("*.npy"))
    assert len(staged) == 4 and "features" not in store.manifest("fmb")
    staged[0].unlink()
    monkeypatch.undo()
    result = encode_features(store, config)
    assert result.encoded == 1 and result.with_features == 4


def test_fmb_errors_are_one_line_naming_the_field(tmp_path, raw):
    store = _ingested(tmp_path, raw)
    with pytest.raises(
        InputError, match=r"no camera stream obs/top; streams: \['side_1', 'wrist_1'\]"
    ):
        encode_features(store, EncodeConfig("fmb", raw, options=SMALL, camera="top"))
    weights = tmp_path / "s3d.pth"
    torch.save(S3DVideo().state_dict(), weights)
    s3d = EncoderOptions(weights=weights, device="cpu", image_size=32)
    with pytest.raises(InputError, match=r"\[--encoder\]: s3d encodes video files"):
        encode_features(store, EncodeConfig("fmb", raw, encoder="s3d", options=s3d))
    with pytest.raises(InputError, match="no video, image folder or episode matches"):
        encode_features(store, EncodeConfig("fmb", tmp_path, options=SMALL))
    assert "features" not in store.manifest("fmb")


def _video_dataset(
    tmp_path: Path,
    seconds: list[float],
    write_video: Callable[..., None],
    write_tables: Callable[..., list[str]],
) -> tuple[Store, Path]:
    """Videos of 1 feature per second (the table's fps 1), brightness rising with time."""
    store = Store(tmp_path / "v.zarr")
    write_tables(store, "toy", [int(s) + 1 for s in seconds])
    media = tmp_path / "media"
    media.mkdir()
    for row, length in enumerate(seconds):
        n = int(length * 16)
        ramp = np.linspace(0, 255, n).astype(np.uint8)[:, None, None, None]
        frames = np.broadcast_to(ramp, (n, 32, 32, 3))
        write_video(media / f"t0_v{row:03d}.mp4", np.ascontiguousarray(frames), fps=16)
    return store, media


def test_s3d_gives_one_512_feature_per_second_of_video(tmp_path, write_video, write_tables):
    store, media = _video_dataset(tmp_path, [2.5, 1.25], write_video, write_tables)
    weights = tmp_path / "s3d.pth"
    torch.save(S3DVideo().state_dict(), weights)
    options = EncoderOptions(weights=weights, device="cpu", image_size=32)
    encode_features(store, EncodeConfig("toy", media, encoder="s3d", options=options))
    features, offsets = _arrays(store, "toy")
    assert features.shape == (3 + 2, 512) and offsets.tolist() == [0, 3, 5]
    assert store.manifest("toy")["features"]["params"]["encoder"]["clip_len"] == 16


def test_image_encoder_on_video_and_on_image_folders(tmp_path, write_video, write_tables):
    from PIL import Image

    store, media = _video_dataset(tmp_path, [2.5, 1.25], write_video, write_tables)
    (media / "t0_v001.mp4").unlink()
    (media / "t0_v001").mkdir()  # video 1 as a folder of four images
    for i in range(4):
        Image.fromarray(np.full((20, 24, 3), 60 * i, np.uint8)).save(media / "t0_v001" / f"{i}.png")
    encode_features(store, EncodeConfig("toy", media, options=SMALL))
    features, offsets = _arrays(store, "toy")
    assert features.shape == (3 + 4, 1280) and offsets.tolist() == [0, 3, 7]


def test_encode_command_writes_features(tmp_path, raw):
    _ingested(tmp_path, raw)
    store_url = str(tmp_path / "s.zarr")
    args = ["features", "encode", "--dataset", "fmb", "--from", str(raw), "--store", store_url]
    small = ["--image-size", "32", "--device", "cpu"]
    result = CliRunner().invoke(main, [*args, *small])
    assert result.exit_code == 0, result.output
    assert "features for 4/4 videos" in result.output and "x 1280" in result.output
    assert _arrays(Store(store_url), "fmb")[0].shape[1] == 1280
    bad = CliRunner().invoke(main, [*args, *small, "--camera", "top"])
    assert bad.exit_code != 0 and bad.output.count("\n") == 1 and "[--camera]" in bad.output
