"""clad.training.resume: which config fields may differ on resume, and the metrics log cut back."""

from __future__ import annotations

import json

from clad.config import build_config
from clad.training.resume import differences, trim_metrics


def test_differences_skip_the_fields_a_resume_may_change():
    saved = build_config("tiny", overrides=["train.seed=1"])
    requested = build_config(
        "tiny",
        overrides=["train.seed=2", "train.diffusion.steps=60", "train.device=cpu",
                   "model.unet.dim_mults=[1, 2, 4]", "out_dir=elsewhere"],
    )  # fmt: skip
    assert [str(d) for d in differences(saved, requested)] == [
        "model.unet.dim_mults ([1, 2] → [1, 2, 4])",
        "train.seed (1 → 2)",
    ]
    assert differences(saved, saved) == []


def test_trim_metrics_keeps_rows_up_to_the_checkpoint(tmp_path):
    rows = [("vae", 2), ("vae", 4), ("diffusion", 2), ("val", 3), ("diffusion", 4), ("val", 6)]
    path = tmp_path / "metrics.jsonl"
    lines = [json.dumps({"stage": s, "step": k, "loss": 1.0}) for s, k in rows]
    path.write_text("\n".join(lines) + '\n{"stage": "diffusion", "st')  # cut by a kill
    trim_metrics(path, {"vae": 4, "classifier": 4, "diffusion": 3})
    kept = [(r["stage"], r["step"]) for r in map(json.loads, path.read_text().splitlines())]
    assert kept == [("vae", 2), ("vae", 4), ("diffusion", 2), ("val", 3)]
    trim_metrics(path, {})  # a fresh start in the same directory
    assert path.read_text() == ""
