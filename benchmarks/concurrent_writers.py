"""Concurrent writers: two ``clad-data windows`` processes at once on one file store.

Usage: python benchmarks/concurrent_writers.py [--trials 20] [--out DIR]

A small simulated release is ingested, imported and embedded once. Each trial then starts two
``clad-data windows`` runs as separate processes at the same moment, cycling through four
cases: the same horizon or two different ones, each without ``--wait`` (the loser must refuse)
and with ``--wait 120`` (both must succeed), all with ``--force`` so every run really writes.
A trial passes when every run either succeeded or refused with exactly one line naming the
lock's holder, ``clad-data validate`` then passes, and every succeeded run's stages are
committed with their arrays (nothing missing). Prints one line per trial and a summary; exits
non-zero if any trial failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = (  # (horizons of run A, run B, --wait)
    ("3", "3", None),
    ("3", "4", None),
    ("4", "4", "120"),
    ("5", "3", "120"),
)
REFUSAL = "[lock]: another writer holds the lock: pid "


def clad_data(*args: str) -> list[str]:
    return [sys.executable, "-c", "from pipeline.cli import main; main()", *args]


def prepare(out: Path) -> str:
    """Simulate a release and build every stage below ``windows``; returns the store path."""
    from pipeline.simulate.crosstask import SimulateConfig, simulate

    sim = out / "sim"
    simulate(SimulateConfig(out=sim, tasks=2, videos_per_task=6, dim=16))
    store = str(out / "s.zarr")
    stages = [
        ["ingest", "crosstask", "--raw", str(sim / "crosstask_release"),
         "--split", str(sim / "split.txt")],
        ["features", "import", "--dataset", "crosstask", "--from", str(sim / "processed_data")],
        ["text", "--dataset", "crosstask", "--encoder", "import", "--name", "sim",
         "--embeddings", str(sim / "act_lang_emb.npz")],
    ]  # fmt: skip
    for stage in stages:
        subprocess.run(clad_data(*stage, "--store", store), check=True, capture_output=True)
    return store


def trial(store: str, horizons: tuple[str, str], wait: str | None) -> tuple[bool, str]:
    """Run two writers at once; (passed, what happened)."""
    extra = ["--wait", wait] if wait else []
    procs = [
        subprocess.Popen(
            clad_data(
                "windows",
                "--dataset",
                "crosstask",
                "--setting",
                "pdpp",
                "--T",
                h,
                "--force",
                "--store",
                store,
                *extra,
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for h in horizons
    ]
    outcomes, problems = [], []
    for h, proc in zip(horizons, procs, strict=True):
        stdout, stderr = proc.communicate(timeout=300)
        if proc.returncode == 0:
            outcomes.append(f"T{h} ok")
            continue
        lines = stderr.strip().splitlines()
        if proc.returncode == 1 and len(lines) == 1 and REFUSAL in lines[0]:
            outcomes.append(f"T{h} refused")
        else:
            outcomes.append(f"T{h} FAILED")
            problems.append(f"T{h}: rc {proc.returncode}: {stderr.strip()[-500:]}")
    if wait and any("refused" in o for o in outcomes):
        problems.append("a run refused although it was told to wait")
    validate = subprocess.run(clad_data("validate", "--store", store), capture_output=True)
    if validate.returncode != 0:
        problems.append(f"validate: {validate.stdout.decode()[-500:]}")
    problems += _missing(store, [h for h, o in zip(horizons, outcomes, strict=True) if "ok" in o])
    return not problems, ", ".join(outcomes) + ("; " + "; ".join(problems) if problems else "")


def _missing(store: str, horizons: list[str]) -> list[str]:
    """Stages (and their window arrays) a succeeded run must have left committed."""
    from schemas.reader import StoreReader
    from schemas.stages import materialise_stage, windows_stage

    manifest = StoreReader(store).manifest("crosstask")
    missing = []
    for h in horizons:
        for stage in (windows_stage("pdpp", int(h)), materialise_stage("pdpp", int(h))):
            if stage not in manifest:
                missing.append(f"{stage} not committed")
        if not (Path(store) / f"crosstask/windows/pdpp_T{h}/obs/zarr.json").is_file():
            missing.append(f"windows/pdpp_T{h}/obs missing")
    return missing


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--out", type=Path, default=None, help="Work directory (default: temp).")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="clad-writers-"))
    store = prepare(out)
    passed, start = 0, time.perf_counter()
    for i in range(args.trials):
        a, b, wait = CASES[i % len(CASES)]
        ok, what = trial(store, (a, b), wait)
        passed += ok
        label = f"T{a} + T{b}" + (f" --wait {wait}" if wait else "")
        print(f"trial {i + 1:2d} ({label}): {'pass' if ok else 'FAIL'}: {what}", flush=True)
    elapsed = time.perf_counter() - start
    print(f"{passed}/{args.trials} trials passed in {elapsed:.0f} s (store {store})")
    return 0 if passed == args.trials else 1


if __name__ == "__main__":
    sys.exit(main())
