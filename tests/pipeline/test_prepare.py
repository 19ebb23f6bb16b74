"""``clad-data prepare`` on archives built from the real fixtures, against the manual stages.

CrossTask: the official release (../shared/fixtures) zipped as ``crosstask_release.zip`` and
simulated S3D-format features for its 2750 videos zipped as ``CrossTask_s3d.zip``
(``processed_data/<task>_<vid>.npy``; some videos without a file, some too short, so the
windows' drop rules are exercised), served on loopback through ``--mirror`` with the packaged
registry. NIV: the fixture csvs and niv_task.json (the registry's pinned files of SCHEMA's
repository, byte-identical) and its features zipped, all given with ``--from`` (no network).
"""

from __future__ import annotations

import threading
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_fetch_server import Loopback

from pipeline.cli import main
from pipeline.fetch.download import DownloadOptions
from pipeline.fetch.prepare import PrepareConfig, prepare_dataset
from pipeline.store import Store
from schemas import InputError

FIXTURES = Path(__file__).resolve().parents[3] / "shared" / "fixtures"
RELEASE = FIXTURES / "crosstask" / "crosstask_release"
EMB = FIXTURES / "crosstask" / "act_lang_emb.npz"
NIV = FIXTURES / "niv"
MANUAL_WINDOWS = (("kepp", 3), ("pdpp", 6))
FAST = DownloadOptions(retries=1, backoff=0.0, timeout=10.0, progress=False)
pytestmark = [
    pytest.mark.skipif(not RELEASE.is_dir(), reason="no shared fixtures"),
    pytest.mark.slow,
]


def zip_dir(archive: Path, root: Path, arc_root: str, compress: int) -> Path:
    with zipfile.ZipFile(archive, "w", compress) as zf:
        for path in sorted(root.rglob("*")):
            if path.is_file():
                zf.write(path, f"{arc_root}/{path.relative_to(root)}")
    return archive


@pytest.fixture(scope="module")
def crosstask(tmp_path_factory, simulated_features):
    """The two CrossTask archives on a loopback server, and the simulated features."""
    work = tmp_path_factory.mktemp("crosstask")
    annotations = sorted((RELEASE / "annotations").glob("*.csv"))
    features = simulated_features(work / "processed_data", annotations)
    with Loopback() as server:
        for name, root, arc, method in (
            ("crosstask_release.zip", RELEASE, "crosstask_release", zipfile.ZIP_DEFLATED),
            ("CrossTask_s3d.zip", features, "processed_data", zipfile.ZIP_STORED),
        ):
            server.files[name] = zip_dir(work / name, root, arc, method).read_bytes()
        yield server, features, work


@pytest.fixture(scope="module")
def prepared(crosstask):
    server, _, work = crosstask
    lines: list[str] = []
    config = PrepareConfig(
        "crosstask", raw_dir=work / "raw", store=str(work / "prepared.zarr"),
        text_encoder="import", text_embeddings=EMB, mirrors=(server.base,), download=FAST,
        workers=2,
    )  # fmt: skip
    return prepare_dataset(config, say=lines.append), lines


@pytest.fixture(scope="module")
def manual(crosstask):
    """The same store built by hand, stage by stage, from the unzipped inputs."""
    from pipeline.distributed import SchedulerConfig
    from pipeline.encoders.text import TextConfig
    from pipeline.sources.base import IngestConfig
    from pipeline.stages.features_import import ImportConfig, import_features
    from pipeline.stages.ingest import run_ingest
    from pipeline.stages.materialise import materialise_windows
    from pipeline.stages.text import embed_actions
    from pipeline.stages.windows import WindowsConfig, build_windows

    _, features, work = crosstask
    store = Store(work / "manual.zarr")
    run_ingest(store, IngestConfig(dataset="crosstask", raw=RELEASE, split="pdpp"))
    scheduler = SchedulerConfig("threads", workers=2)
    options = ImportConfig("crosstask", features, scheduler=scheduler, allow_missing=True)
    import_features(store, options)
    embed_actions(store, TextConfig("crosstask", encoder="import", embeddings=EMB))
    counts = {}
    for setting, horizon in MANUAL_WINDOWS:  # two of the eight, to keep the test short
        result = build_windows(store, WindowsConfig("crosstask", setting, horizon))
        materialise_windows(store, "crosstask", setting, horizon, text_encoder="import")
        counts[result.table] = result.n_windows
    return store, counts


def test_prepare_gives_the_manual_stages_tables_and_windows(prepared, manual, crosstask):
    result, _ = prepared
    store, counts = manual
    ours = Store(result.store)
    assert set(store.tables("crosstask")) < set(ours.tables("crosstask"))
    for table in store.tables("crosstask"):
        assert ours.read_table("crosstask", table).equals(store.read_table("crosstask", table))
    assert {t: result.windows[t] for t in counts} == counts
    assert len(result.windows) == 8 and len(ours.tables("crosstask")) == 5 + 2 * 8
    assert ours.has_table("crosstask", "transitions")  # KEPP and SCHEMA read it
    for name in ("kepp_T3", "pdpp_T6"):
        for array in ("obs", "text", "actions", "task", "split"):
            path = f"windows/{name}/{array}"
            mine, theirs = ours.group("crosstask")[path][:], store.group("crosstask")[path][:]
            np.testing.assert_array_equal(mine, theirs)
    drops = store.read_table("crosstask", "windows_kepp_T3_drops").column("reason").to_pylist()
    assert {"missing_features", "any_start_beyond"} <= set(drops)


def test_prepare_ingest_counts_are_the_readmes(prepared):
    result, lines = prepared
    store = Store(result.store)
    counts = {t: store.read_table("crosstask", t).num_rows for t in ("tasks", "actions", "videos")}
    assert counts == {"tasks": 18, "actions": 105, "videos": 2750}
    assert store.read_table("crosstask", "steps").num_rows == 20919
    splits = store.read_table("crosstask", "videos").column("split").to_pylist()
    assert (splits.count("train"), splits.count("test"), splits.count("val")) == (1943, 805, 2)
    assert [s.name for s in result.stages][:4] == ["fetch", "ingest", "features import", "text"]
    assert all(s.written for s in result.stages) and not result.up_to_date
    assert [s.name for s in result.stages][4:] == [
        "windows pdpp T=3,4,5,6",
        "windows kepp T=3,4,5,6",
        "transitions",
    ]
    [kepp] = [line for line in lines if line.startswith("[windows kepp T=3,4,5,6] ")]
    assert kepp.index("windows_kepp_T3: ") < kepp.index("; windows_kepp_T6: ")


def test_a_rerun_is_a_no_op_that_says_so(prepared, crosstask, monkeypatch):
    monkeypatch.setattr("pipeline.fetch.prepare.has_gpu", lambda: True)  # the paper preset
    result, _ = prepared
    server, _, work = crosstask
    store = Store(result.store)
    manifest, before = store.manifest("crosstask"), len(server.requests)
    args = [
        "prepare", "crosstask", "--raw-dir", str(work / "raw"), "--store", result.store,
        "--text-encoder", "import", "--text-embeddings", str(EMB), "--mirror", server.base,
        "--no-progress",
    ]  # fmt: skip
    out = CliRunner().invoke(main, args)
    assert out.exit_code == 0, out.output
    assert "crosstask: nothing to do, every stage is up to date in" in out.output
    assert out.output.strip().splitlines()[-1] == (
        f"next: clad-train --store {result.store} --dataset crosstask --setting kepp --T 3 "
        "--preset paper --out runs/crosstask_clad_kepp_T3"
    )
    assert len(server.requests) == before and store.manifest("crosstask") == manifest
    assert (work / "raw" / "clad-sources.lock").is_file()
    monkeypatch.setattr("pipeline.fetch.prepare.has_gpu", lambda: False)  # a CPU-only machine
    out = CliRunner().invoke(main, args)
    assert out.output.strip().splitlines()[-1] == (
        f"next: clad-train --store {result.store} --dataset crosstask --setting kepp --T 3 "
        "--preset small --out runs/crosstask_clad_kepp_T3_small   # no GPU here: the paper "
        "preset trains for days on a CPU"
    )


def rerun_args(result, crosstask) -> list[str]:
    server, _, work = crosstask
    return [
        "prepare", "crosstask", "--raw-dir", str(work / "raw"), "--store", result.store,
        "--text-encoder", "import", "--text-embeddings", str(EMB), "--mirror", server.base,
        "--no-progress",
    ]  # fmt: skip


def test_prepare_waits_for_another_writer_only_with_wait(prepared, crosstask):
    result, _ = prepared
    args = rerun_args(result, crosstask)
    with Store(result.store).writing("crosstask", "text:other"):
        for extra, said in (
            ([], "--wait SECONDS to wait"),
            (["--wait", "0.2"], "after waiting 0.2 s"),
        ):
            refused = CliRunner().invoke(main, [*args, *extra])
            assert refused.exit_code == 1 and "Traceback" not in refused.output
            last = refused.output.strip().splitlines()[-1]
            assert "another writer holds the lock: pid" in last and "stage text:other" in last
            assert said in last
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with Store(result.store).writing("crosstask", "text:other"):
            held.set()
            release.wait(10)
            time.sleep(0.3)

    holder = threading.Thread(target=hold)
    holder.start()
    held.wait(10)
    release.set()  # the holder lets go 0.3 s later: --wait 30 gets the lock then
    waited = CliRunner().invoke(main, [*args, "--wait", "30"])
    holder.join()
    assert waited.exit_code == 0, waited.output
    assert "crosstask: nothing to do, every stage is up to date in" in waited.output


def niv_offline(tmp_path: Path, simulated_features: Callable[..., Path]) -> PrepareConfig:
    """The NIV fixture files and simulated features archived, on disk (``--from``)."""
    offline = tmp_path / "offline"
    offline.mkdir()
    for path in (NIV / "niv_task.json", *sorted((NIV / "csvs").glob("*.csv"))):
        (offline / path.name).write_bytes(path.read_bytes())
    features = simulated_features(tmp_path / "processed_data", list((NIV / "csvs").glob("*.csv")))
    zip_dir(offline / "NIV_s3d.zip", features, "processed_data", zipfile.ZIP_STORED)
    emb = tmp_path / "emb.npz"
    np.savez(emb, ids=np.arange(1, 49), emb=np.random.default_rng(0).random((48, 8)))
    return PrepareConfig(
        "niv", raw_dir=tmp_path / "raw", store=str(tmp_path / "s.zarr"), text_encoder="import",
        text_embeddings=emb, sources=(offline,), download=FAST, workers=1,
    )  # fmt: skip


def test_prepare_niv_offline_from_archives_on_disk(tmp_path, simulated_features):
    result = prepare_dataset(niv_offline(tmp_path, simulated_features), say=lambda _: None)
    assert sorted(result.windows) == [
        "windows_kepp_T3", "windows_kepp_T4", "windows_pdpp_T3", "windows_pdpp_T4",
    ]  # fmt: skip
    assert "--set model.diffusion.n_steps=50" in result.next_command
    videos = Store(result.store).read_table("niv", "videos")
    assert videos.num_rows == 148


def test_a_horizon_that_cannot_be_materialised_stops_its_setting_before_any_write(
    tmp_path, monkeypatch, simulated_features
):
    from pipeline.stages import materialise

    def refuse_t4(store, dataset, setting, horizon, *rest):
        if horizon == 4:
            raise InputError(f"windows_{setting}_T4", "no train windows (stand-in)")
        return real(store, dataset, setting, horizon, *rest)

    real = materialise.check_materialisable
    monkeypatch.setattr(materialise, "check_materialisable", refuse_t4)
    config = niv_offline(tmp_path, simulated_features)
    with pytest.raises(InputError, match="no train windows"):
        prepare_dataset(config, say=lambda _: None)
    store = Store(config.store)
    assert not [
        t for t in store.tables("niv") if t.startswith("windows")
    ]  # T3 checked, not written
    assert not [s for s in store.manifest("niv") if "windows" in s]


def test_a_dry_run_lists_what_would_be_fetched_and_built_and_writes_nothing(prepared, tmp_path):
    from pipeline.fetch.prepare import plan_prepare

    result, _ = prepared
    done = PrepareConfig("crosstask", raw_dir=Path(result.store).parent / "raw",
                         store=result.store, text_encoder="import", text_embeddings=EMB)  # fmt: skip
    lines = plan_prepare(done)
    assert "[fetch] crosstask/annotations: up to date" in lines
    assert "[crosstask] windows:kepp_T6: committed (a real run re-checks its inputs)" in lines
    assert "[crosstask] text:import: committed (a real run re-checks its inputs)" in lines
    fresh = tmp_path / "fresh"
    args = ["prepare", "crosstask", "--raw-dir", str(fresh / "raw"), "--store",
            str(fresh / "s.zarr"), "--curation", "schema", "--dry-run"]  # fmt: skip
    out = CliRunner().invoke(main, args)
    assert out.exit_code == 0, out.output
    assert "[fetch] crosstask/annotations: would fetch crosstask_release.zip" in out.output
    assert "[fetch] schema/crosstask.crosstask_idices.json: would fetch" in out.output
    assert "[crosstask-schema] windows:schema_T3: would run" in out.output
    assert "[crosstask-schema] text" not in out.output  # SCHEMA's curation has no text stage
    assert not fresh.exists()  # nothing fetched, nothing written
