"""Visual encoders: output shapes, real ImageNet embeddings, the S3D weight loader, media I/O."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("efficientnet_lite_pytorch")

from pipeline.encoders.visual import EncoderOptions, get_encoder, known_encoders  # noqa: E402
from pipeline.encoders.visual.media import read_image, video_seconds  # noqa: E402
from pipeline.encoders.visual.s3d import S3DVideo  # noqa: E402
from schemas import InputError  # noqa: E402

MILITARY_UNIFORM = 652  # the ImageNet class of the Grace Hopper portrait


def _sample_image(name: str) -> np.ndarray:
    import matplotlib

    path = Path(matplotlib.get_data_path()) / "sample_data" / name
    if not path.is_file():
        pytest.skip(f"matplotlib sample image {name} is absent")
    return read_image(path)


@pytest.fixture(scope="module")
def lite0():
    return get_encoder("efficientnet-lite0", EncoderOptions(device="cpu"))


def test_registry_knows_both_encoders_and_refuses_others():
    assert {"efficientnet-lite0", "s3d"} <= set(known_encoders())
    with pytest.raises(InputError, match="unknown encoder 'resnet9000'"):
        get_encoder("resnet9000")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_a_gpu_is_a_user_error():
    with pytest.raises(InputError, match="--device.*cuda, but no CUDA device is available"):
        get_encoder("efficientnet-lite0", EncoderOptions(device="cuda"))


def test_efficientnet_shape_at_a_small_input_size():
    encoder = get_encoder("efficientnet-lite0", EncoderOptions(device="cpu", image_size=64))
    frames = np.random.default_rng(0).integers(0, 256, (3, 50, 70, 3), dtype=np.uint8)
    features = encoder.encode(frames)
    assert features.shape == (3, 1280) and features.dtype == np.float32
    assert encoder.describe()["weights_sha256"]


def test_efficientnet_weights_are_the_real_imagenet_ones(lite0):
    photo = _sample_image("grace_hopper.jpg")
    features = torch.from_numpy(lite0.encode(photo[None]))
    logits = lite0.model._fc(features)  # the packaged classifier head on our embedding
    assert int(logits.argmax()) == MILITARY_UNIFORM


def test_frames_of_one_scene_are_closer_than_an_unrelated_image(lite0):
    photo = _sample_image("grace_hopper.jpg")
    scene = np.stack(
        [photo[dy : dy + 440, dx : dx + 440] for dy, dx in [(0, 0), (40, 30), (70, 60)]]
    )
    unrelated = _sample_image("Minduka_Present_Blue_Pack.png")
    features = lite0.encode(scene)
    other = lite0.encode(unrelated[None])[0]

    def cosine(a, b):
        return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))

    within = [cosine(features[i], features[j]) for i, j in [(0, 1), (0, 2), (1, 2)]]
    across = [cosine(f, other) for f in features]
    assert min(within) > max(across) + 0.3  # measured: 0.86 vs 0.24


def _random_s3d(path: Path, with_text_tower: bool = False) -> S3DVideo:
    torch.manual_seed(0)
    model = S3DVideo()
    for module in model.modules():  # non-trivial batch-norm statistics, so loading matters
        if isinstance(module, torch.nn.BatchNorm3d):
            module.running_mean.uniform_(-0.1, 0.1)
            module.running_var.uniform_(0.5, 1.5)
    state = model.state_dict()
    if with_text_tower:  # the released file also holds the text tower
        state["text_module.fc1.weight"] = torch.zeros(4, 3)
    torch.save(state, path)
    return model.eval()


def test_s3d_loader_round_trips_saved_weights(tmp_path):
    model = _random_s3d(tmp_path / "s3d.pth", with_text_tower=True)
    encoder = get_encoder(
        "s3d", EncoderOptions(weights=tmp_path / "s3d.pth", device="cpu", image_size=64)
    )
    clips = np.random.default_rng(1).integers(0, 256, (2, 16, 64, 64, 3), dtype=np.uint8)
    features = encoder.encode(clips)
    assert features.shape == (2, 512) and features.dtype == np.float32
    expected = model(torch.from_numpy(clips).permute(0, 4, 1, 2, 3).float() / 255)
    np.testing.assert_allclose(features, expected.detach().numpy(), rtol=1e-4, atol=1e-5)


def test_s3d_refuses_missing_or_mismatched_weights(tmp_path):
    with pytest.raises(InputError, match="needs a weights file"):
        get_encoder("s3d", EncoderOptions(device="cpu"))
    state = S3DVideo().state_dict()
    del state["fc.bias"]
    torch.save(state, tmp_path / "partial.pth")
    with pytest.raises(InputError, match="not S3D video weights"):
        get_encoder("s3d", EncoderOptions(weights=tmp_path / "partial.pth", device="cpu"))


def test_video_is_sampled_on_a_fixed_clock(tmp_path, write_video):
    # 2.5 s at 20 fps; each frame's brightness is its index, so samples reveal their frame
    frames = np.repeat(np.arange(50, dtype=np.uint8)[:, None, None, None] * 5, 3, axis=3)
    write_video(tmp_path / "v.mp4", np.broadcast_to(frames, (50, 32, 48, 3)), fps=20)
    seconds = list(video_seconds(tmp_path / "v.mp4", per_second=4, size=16))
    assert len(seconds) == 3  # seconds 0, 1, 2 (the last one part-filled)
    assert all(s.shape == (4, 16, 16, 3) for s in seconds)
    # targets at 0.125, 0.375, ... s pick frames 2, 7, 12, 17, 22, ...; codecs blur a little
    brightness = np.concatenate([s[:, 8, 8, 0] for s in seconds]).astype(int)
    np.testing.assert_allclose(brightness[:6], [10, 35, 60, 85, 110, 135], atol=8)
    assert (brightness[-2:] == brightness[-1]).all()  # the tail holds the last frame
