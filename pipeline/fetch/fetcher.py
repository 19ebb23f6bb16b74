"""``clad-data fetch``: a dataset's artifacts, downloaded or taken from disk, verified, unpacked.

Layout under the download directory ``to`` (``--to``, or ``prepare --raw-dir``)::

    to/clad-sources.lock        size + sha256 of every artifact seen (unless --lock elsewhere)
    to/downloads/<file>[.part]  downloaded archives (kept: they are what the lock vouches for)
    to/<dataset>/               the extracted archives and plain files, merged
    to/<dataset>/.clad-fetch.json  artifact -> sha256 of what was unpacked there

Per artifact, in order: (1) if ``.clad-fetch.json`` says this artifact was unpacked from the
bytes the lock (or registry) records, it is done, without touching the network; (2) a file of
that name in a ``--from`` path is used where it lies, else it is downloaded from each
``--mirror`` (``<mirror>/<file>``) and then each registry URL; (3) its size and sha256 are
checked against the registry's, else the lock's, else recorded in the lock as the reference
for later; (4) archives are extracted safely, plain files copied.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.fetch.download import DownloadOptions, download
from pipeline.fetch.extract import Limits, extract
from pipeline.fetch.lockfile import LOCK_NAME, LockEntry, LockFile, check_digest
from pipeline.fetch.registry import Artifact, DatasetSources, load_registry
from schemas import InputError

MARKER = ".clad-fetch.json"
DOWNLOADS = "downloads"
_ARCHIVE_MAGIC = {"zip": (b"PK\x03\x04", b"PK\x05\x06")}


@dataclass(frozen=True)
class FetchConfig:
    """Settings of one ``clad-data fetch`` run."""

    dataset: str
    to: Path = Path("clad-raw")  # download directory (holds every dataset)
    mirrors: tuple[str, ...] = ()  # base URLs tried before the registry's: <mirror>/<file>
    sources: tuple[Path, ...] = ()  # --from: files, or directories holding them by name
    lock: Path | None = None  # None: <to>/clad-sources.lock
    registry: Path | None = None  # None: the packaged registry
    download: DownloadOptions = field(default_factory=DownloadOptions)
    limits: Limits = field(default_factory=Limits)

    @property
    def lock_path(self) -> Path:
        return Path(self.lock) if self.lock is not None else Path(self.to) / LOCK_NAME

    @property
    def dataset_dir(self) -> Path:
        return Path(self.to) / self.dataset


@dataclass(frozen=True)
class ArtifactResult:
    """What happened to one artifact."""

    key: str
    state: str  # "up to date", "downloaded", "from disk"
    origin: str  # the URL or path the bytes came from ("" when up to date)
    sha256: str
    recorded: bool  # True: first sighting, written to the lock


@dataclass(frozen=True)
class FetchResult:
    """A fetched dataset: where its parts are and what was done."""

    dataset: str
    root: Path  # to/<dataset>
    artifacts: tuple[ArtifactResult, ...]
    lock: Path

    @property
    def up_to_date(self) -> bool:
        return all(a.state == "up to date" for a in self.artifacts)


def fetch_dataset(config: FetchConfig, say: Callable[[str], None] = print) -> FetchResult:
    """Make ``to/<dataset>`` hold every artifact of the dataset, verified."""
    sources = load_registry(config.registry).get(config.dataset)
    lock = LockFile(config.lock_path)
    results = [_fetch_one(a, config, lock, say) for a in sources.artifacts]
    return FetchResult(config.dataset, config.dataset_dir, tuple(results), lock.path)


def _fetch_one(artifact: Artifact, config: FetchConfig, lock: LockFile, say) -> ArtifactResult:
    entry = lock.get(artifact.key)
    expected = artifact.sha256 or (entry.sha256 if entry else None)
    done = _read_marker(config.dataset_dir).get(artifact.name)
    if done is not None and (expected is None or done == expected):
        return ArtifactResult(artifact.key, "up to date", "", done, False)
    path, origin, state = _obtain(artifact, config, say)
    downloaded = state == "downloaded"
    sha256, first = _verify(artifact, path, origin, lock, downloaded)
    try:
        _unpack(artifact, path, config, say)
    except Exception:
        if downloaded:  # refused bytes must not be reused by a re-run
            path.unlink(missing_ok=True)
        raise
    if first is not None:  # recorded only once the artifact was verified and unpacked
        lock.record(artifact.key, first)
    _write_marker(config.dataset_dir, artifact.name, sha256)
    return ArtifactResult(artifact.key, state, origin, sha256, first is not None)


def _unpack(artifact: Artifact, path: Path, config: FetchConfig, say) -> None:
    if artifact.kind == "file":
        _place_file(path, config.dataset_dir / artifact.file)
        return
    _check_magic(artifact, path)
    say(f"{artifact.key}: extracting {path.name} into {config.dataset_dir}")
    extract(path, artifact.kind, config.dataset_dir, artifact.key, config.limits)


def _obtain(artifact: Artifact, config: FetchConfig, say) -> tuple[Path, str, str]:
    """(path, origin, state): a --from file where it lies, else a download."""
    local = find_local(artifact.file, config.sources)
    if local is not None:
        return local, str(local), "from disk"
    if artifact.kind == "file":
        dest = config.dataset_dir / DOWNLOADS / artifact.file
    else:
        dest = Path(config.to) / DOWNLOADS / artifact.file
    urls = [f"{m.rstrip('/')}/{artifact.file}" for m in config.mirrors] + list(artifact.urls)
    if not urls:
        manual = f" Known copies: {'; '.join(artifact.manual)}." if artifact.manual else ""
        raise InputError(
            artifact.key,
            f"no public URL is known for {artifact.file}; pass --from PATH holding it "
            f"(or --mirror URL).{manual}",
            "--from",
        )
    say(f"{artifact.key}: downloading {artifact.file}")
    url = download(artifact.key, urls, dest, config.download)
    return dest, url, "downloaded"


def find_local(name: str, sources: Sequence[Path]) -> Path | None:
    """The first ``--from`` path that is, or directly holds, a file called ``name``."""
    for source in map(Path, sources):
        if source.is_file() and source.name == name:
            return source
        if source.is_dir() and (source / name).is_file():
            return source / name
    return None


def _verify(
    artifact: Artifact, path: Path, origin: str, lock: LockFile, downloaded: bool
) -> tuple[str, LockEntry | None]:
    """Check size and sha256 against the registry, else the lock; the entry of a first sighting."""
    import pooch

    entry = lock.get(artifact.key)
    if artifact.sha256:
        expected, where = (artifact.size, artifact.sha256), "the source registry"
    elif entry is not None:
        expected, where = (entry.size, entry.sha256), str(lock.path)
    else:
        expected, where = None, ""
    try:
        actual = pooch.file_hash(str(path), alg="sha256")
        check_digest(artifact.key, path, expected, actual, where)
    except Exception:
        if downloaded:  # untrusted bytes: do not keep them where a re-run would reuse them
            path.unlink(missing_ok=True)
        raise
    if entry is not None:
        return actual, None
    url = origin if downloaded else f"file:{path.name}"
    return actual, LockEntry(artifact.file, path.stat().st_size, actual, url)


def _check_magic(artifact: Artifact, path: Path) -> None:
    """A web page saved in place of an archive (a moved URL) gets a clear message."""
    magic = _ARCHIVE_MAGIC.get(artifact.kind)
    with open(path, "rb") as f:
        head = f.read(512)
    if magic and not head.startswith(magic):
        looks = "an HTML page" if b"<html" in head.lower() else "not a zip archive"
        raise InputError(
            artifact.key,
            f"{path.name} is {looks}: the URL may have moved; try --mirror URL or --from FILE",
        )


def _place_file(src: Path, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    if src.resolve() == dest.resolve():
        return
    if src.parent.name == DOWNLOADS and src.parent.parent == dest.parent:
        src.replace(dest)  # our own download: move, do not copy
        return
    staged = dest.with_name(dest.name + ".tmp")
    shutil.copyfile(src, staged)
    os.replace(staged, dest)


def _read_marker(root: Path) -> dict[str, str]:
    path = root / MARKER
    if not path.is_file():
        return {}
    try:
        return dict(json.loads(path.read_text()))
    except ValueError:
        return {}  # a damaged marker only costs a re-verification


def _write_marker(root: Path, name: str, sha256: str) -> None:
    marker = {**_read_marker(root), name: sha256}
    root.mkdir(parents=True, exist_ok=True)
    staged = root / (MARKER + ".tmp")
    staged.write_text(json.dumps(marker, indent=2, sort_keys=True) + "\n")
    os.replace(staged, root / MARKER)


def locate(sources: DatasetSources, root: Path) -> tuple[Path, Path | None]:
    """The ingest ``--raw`` and the features directory inside a fetched dataset."""
    raw = _shallowest(root, sources.raw_marker, want_dir=False)
    features = _shallowest(root, sources.features_dir, want_dir=True)
    if raw is None:
        raise InputError(root, f"no {sources.raw_marker} under it: fetch the annotations first")
    return raw.parent, features


def _shallowest(root: Path, name: str | None, want_dir: bool) -> Path | None:
    if name is None:
        return None
    found = [p for p in root.rglob(name) if p.is_dir() == want_dir and _visible(p, root)]
    found.sort(key=lambda p: (len(p.relative_to(root).parts), str(p)))
    return found[0] if found else None


def _visible(path: Path, root: Path) -> bool:
    """Not inside a staging folder or the downloads folder."""
    return not any(
        part.startswith(".") or part == DOWNLOADS for part in path.relative_to(root).parts[:-1]
    )
