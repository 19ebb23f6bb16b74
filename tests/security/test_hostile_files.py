"""Hostile files through the real CLIs: no code runs, one line, exit non-zero, store unchanged.

Every pickle payload of ``payloads.PAYLOADS`` is handed to each command that reads a user's
pickles (``features import`` as a raw pickle, an object ``.npy`` and an ``.npz`` member;
``ingest fmb`` as an episode; ``text --encoder s3d`` as the dictionary), malformed array files
to the same commands, and malicious checkpoints to ``clad-eval`` and ``clad-plan``.
"""

from __future__ import annotations

import contextlib
import io
import pickle

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from pipeline.cli import main
from security.cases import assert_refused, digest
from security.payloads import (
    PAYLOADS,
    WRAPPERS,
    RunsExec,
    RunsShell,
    as_npy,
    dotted,
    inst_opcode,
    torch_archive,
)

PAYLOAD_IDS = [p.name for p in PAYLOADS]


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # numpy.core, named by a payload
@pytest.mark.parametrize("payload", [p for p in PAYLOADS if p.live], ids=lambda p: p.name)
def test_live_payloads_do_run_code_under_plain_pickle(payload, tmp_path):
    """The suite's exploits are real: an unrestricted unpickler creates the marker."""
    marker = tmp_path / "marker"
    with contextlib.suppress(Exception):  # some fail after the code ran, as a BUILD may
        pickle.loads(payload.build(marker))
    assert marker.exists()


def _features_import(case) -> object:
    args = ["features", "import", "--dataset", "toy", "--from", str(case.inputs)]
    return CliRunner().invoke(main, [*args, "--store", str(case.store), "--workers", "1"])


@pytest.mark.parametrize("wrapper", sorted(WRAPPERS))
@pytest.mark.parametrize("payload", PAYLOADS, ids=PAYLOAD_IDS)
def test_features_import_refuses_hostile_pickles(features_case, payload, wrapper):
    before = features_case.digest()
    target = features_case.inputs / "t0_v001.npy"
    if wrapper == "npz":
        target.unlink()
        target = target.with_suffix(".npz")
    target.write_bytes(WRAPPERS[wrapper](payload.build(features_case.marker)))
    assert_refused(_features_import(features_case), target.name)
    assert not features_case.marker.exists()
    assert features_case.digest() == before


@pytest.mark.parametrize("wrapper", ["raw", "npy"])
@pytest.mark.parametrize("payload", PAYLOADS, ids=PAYLOAD_IDS)
def test_ingest_fmb_refuses_hostile_episodes(fmb_case, payload, wrapper):
    before = fmb_case.digest()
    episode = sorted(fmb_case.inputs.rglob("*.npy"))[1]
    episode.write_bytes(WRAPPERS[wrapper](payload.build(fmb_case.marker)))
    args = ["ingest", "fmb", "--raw", str(fmb_case.inputs), "--store", str(fmb_case.store)]
    assert_refused(CliRunner().invoke(main, args), episode.name, "[pickle]")
    assert not fmb_case.marker.exists()
    assert fmb_case.digest() == before


def _text_s3d(case) -> object:
    args = ["text", "--dataset", "toy", "--encoder", "s3d", "--store", str(case.store)]
    args += ["--weights", str(case.inputs / "s3d_howto100m.pth")]
    return CliRunner().invoke(main, [*args, "--dictionary", str(case.inputs / "s3d_dict.npy")])


def test_text_s3d_template_is_accepted(text_case):
    """The template dictionary and weights work, so the refusals below are the payload's."""
    result = _text_s3d(text_case)
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("payload", PAYLOADS, ids=PAYLOAD_IDS)
def test_text_s3d_refuses_hostile_dictionaries(text_case, payload):
    before = text_case.digest()
    (text_case.inputs / "s3d_dict.npy").write_bytes(as_npy(payload.build(text_case.marker)))
    assert_refused(_text_s3d(text_case), "s3d_dict.npy")
    assert not text_case.marker.exists()
    assert text_case.digest() == before


def _header(shape: tuple, descr: str = "<f4") -> bytes:
    f = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        f, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    return f.getvalue()


def _npz_with_object_member() -> bytes:
    f = io.BytesIO()
    np.savez(f, frames_features=np.array([{"a": 1}], dtype=object))
    return f.getvalue()


MALFORMED = {  # name -> (bytes, what the one line says)
    "absurd-shape": (_header((10**12, 512)) + b"\0" * 64, "header says shape (1000000000000, 512)"),
    "truncated-plain": (_header((50, 8)) + b"\0" * 100, "header says shape (50, 8)"),
    "garbage": (b"\x01\x02 not an array at all \xfe" * 10, "not a readable pickle"),
    "empty": (b"", "not a readable pickle"),
    "bad-header": (b"\x93NUMPY\x01\x00\x10\x00{'descr': <f4}\n", "unreadable .npy header"),
    "npz-object-member": (_npz_with_object_member(), "an object array (a pickle) is refused"),
    "npz-truncated": (_npz_with_object_member()[:60], "not a readable .npz"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_features_import_refuses_malformed_arrays(features_case, name):
    data, message = MALFORMED[name]
    before = features_case.digest()
    target = features_case.inputs / "t0_v001.npy"
    if name.startswith("npz"):
        target.unlink()
        target = target.with_suffix(".npz")
    target.write_bytes(data)
    assert_refused(_features_import(features_case), target.name, message)
    assert features_case.digest() == before


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_ingest_fmb_refuses_malformed_episodes(fmb_case, name):
    data, message = MALFORMED[name]
    before = fmb_case.digest()
    episode = sorted(fmb_case.inputs.rglob("*.npy"))[0]
    episode.write_bytes(data)
    args = ["ingest", "fmb", "--raw", str(fmb_case.inputs), "--store", str(fmb_case.store)]
    assert_refused(CliRunner().invoke(main, args), episode.name, message)
    assert fmb_case.digest() == before


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_text_s3d_refuses_malformed_dictionaries(text_case, name):
    data, message = MALFORMED[name]
    before = text_case.digest()
    (text_case.inputs / "s3d_dict.npy").write_bytes(data)
    assert_refused(_text_s3d(text_case), "s3d_dict.npy", message)
    assert text_case.digest() == before


CHECKPOINTS = {  # name -> writes a hostile checkpoint at the path, with this marker
    "reduce-os-system": lambda path, m: torch.save({"model": {}, "x": RunsShell(m)}, path),
    "reduce-exec": lambda path, m: torch.save({"model": {}, "x": RunsExec(m)}, path),
    "dotted-eval-data.pkl": lambda path, m: torch_archive(
        dotted("numpy._core", "numeric.builtins.eval")(m), path
    ),
    "inst-opcode-data.pkl": lambda path, m: torch_archive(inst_opcode(m), path),
}


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # torch, on a doctored data.pkl
@pytest.mark.parametrize("command", ["eval", "plan"])
@pytest.mark.parametrize("kind", sorted(CHECKPOINTS))
def test_clad_eval_and_plan_refuse_malicious_checkpoints(features_case, tmp_path, kind, command):
    from clad.commands.evaluate import evaluate
    from clad.commands.plan import plan

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    CHECKPOINTS[kind](run / "checkpoints" / "last.pt", features_case.marker)
    np.save(tmp_path / "obs.npy", np.zeros(8, np.float32))
    before = (features_case.digest(), digest(run))
    if command == "eval":
        args = ["--run", str(run), "--store", str(features_case.store), "--device", "cpu"]
        result = CliRunner().invoke(evaluate, args)
    else:
        obs = str(tmp_path / "obs.npy")
        args = ["--run", str(run), "--start", obs, "--goal", obs, "--device", "cpu"]
        result = CliRunner().invoke(plan, [*args, "--start-text", "a", "--goal-text", "b"])
    assert_refused(result, "last.pt")
    assert not features_case.marker.exists()
    assert (features_case.digest(), digest(run)) == before
