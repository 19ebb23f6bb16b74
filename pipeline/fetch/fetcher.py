"""``clad-data fetch``: a dataset's artifacts, downloaded or taken from disk, verified, unpacked.

Under ``to``: ``clad-sources.lock``, ``downloads/``, ``<dataset>/`` and the tool's own
``.clad-fetch/``. A fetch holds the dataset's writer lock. Per artifact: done already, else taken
from ``--from``, a mirror or a registry URL; checked against the registry or the lock; unpacked
into staging and moved into place whole. Details: docs/data.md#real-datasets-fetch-and-prepare.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.fetch.content import HEAD, Expected, head_problem
from pipeline.fetch.download import DownloadOptions, download
from pipeline.fetch.extract import Limits, extract
from pipeline.fetch.lockfile import LOCK_NAME, LockEntry, LockFile, check_digest
from pipeline.fetch.place import Done, FetchState, is_done, place
from pipeline.fetch.registry import Artifact, DatasetSources, load_registry
from schemas import InputError

DOWNLOADS = "downloads"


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
    wait: float = 0.0  # seconds to wait for another fetch of this dataset, then refuse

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
    """Make ``to/<dataset>`` hold every artifact of the dataset, verified, under its lock."""
    sources = load_registry(config.registry).get(config.dataset)
    state = FetchState(Path(config.to), config.dataset)
    with state.writing(config.dataset_dir, config.wait):
        lock = LockFile(config.lock_path)  # read under the lock: a waiter sees what was recorded
        results = [_fetch_one(a, config, lock, state, say) for a in sources.artifacts]
    return FetchResult(config.dataset, config.dataset_dir, tuple(results), lock.path)


def _fetch_one(
    artifact: Artifact, config: FetchConfig, lock: LockFile, state: FetchState, say
) -> ArtifactResult:
    entry = lock.get(artifact.key)
    expected = artifact.sha256 or (entry.sha256 if entry else None)
    records = state.records()
    done = records.get(artifact.name)
    if done is not None and is_done(done, expected, config.dataset_dir):
        return ArtifactResult(artifact.key, "up to date", "", done.sha256, False)
    path, origin, how = _obtain(artifact, config, _expected(artifact, entry, config), say)
    downloaded = how == "downloaded"
    try:
        _check_content(artifact, path, downloaded)
        sha256, first = _verify(artifact, path, origin, lock, downloaded)
        others = {f"{artifact.dataset}/{n}": d for n, d in records.items() if n != artifact.name}
        files = _unpack(artifact, path, config, state.staging(artifact.name), others, say)
    except Exception:
        if downloaded:  # refused bytes must not be reused by a re-run
            path.unlink(missing_ok=True)
        raise
    if first is not None:  # recorded only once the artifact was verified and unpacked
        lock.record(artifact.key, first)
    state.record(artifact.name, Done(sha256, files))
    return ArtifactResult(artifact.key, how, origin, sha256, first is not None)


def _expected(artifact: Artifact, entry: LockEntry | None, config: FetchConfig) -> Expected:
    """What a download must be: the artifact's kind, capped at the smallest size recorded."""
    known = [(artifact.size, "the registry records"), (entry and entry.size, "the lock records")]
    sizes = [(size, where) for size, where in known if isinstance(size, int)]
    cap, where = min(sizes) if sizes else (config.download.max_bytes, "--max-download-gb allows")
    return Expected(artifact.kind, artifact.file, cap, where)


def _unpack(
    artifact: Artifact, path: Path, config: FetchConfig, staging: Path, others, say
) -> tuple[str, ...]:
    """Unpack (or copy) into ``staging``, then move into the dataset folder whole; its files."""
    try:
        if artifact.kind == "file":
            shutil.rmtree(staging, ignore_errors=True)
            staging.mkdir(parents=True)
            ours = path.parent == Path(config.to) / DOWNLOADS  # our own download: move it
            (shutil.move if ours else shutil.copyfile)(path, staging / artifact.file)
        else:
            say(f"{artifact.key}: extracting {path.name} into {config.dataset_dir}")
            extract(path, artifact.kind, staging, artifact.key, config.limits)
        return place(staging, config.dataset_dir, artifact.key, others)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _obtain(
    artifact: Artifact, config: FetchConfig, expected: Expected, say
) -> tuple[Path, str, str]:
    """(path, origin, state): a --from file where it lies, else a download."""
    local = find_local(artifact.file, config.sources)
    if local is not None:
        return local, str(local), "from disk"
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
    url = download(artifact.key, urls, dest, expected, config.download)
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
    actual = pooch.file_hash(str(path), alg="sha256")
    check_digest(artifact.key, path, expected, actual, where)
    if entry is not None:
        return actual, None
    url = origin if downloaded else f"file:{path.name}"
    return actual, LockEntry(artifact.file, path.stat().st_size, actual, url)


def _check_content(artifact: Artifact, path: Path, downloaded: bool) -> None:
    """A web page (or another format) saved in place of the artifact gets a clear message."""
    with open(path, "rb") as f:
        head = f.read(HEAD)
    problem = head_problem(Expected(artifact.kind, artifact.file, 0, ""), head)
    if problem is not None:
        hint = ": the URL may have moved; try --mirror URL or --from FILE" if downloaded else ""
        raise InputError(artifact.key, f"{path.name} is {problem}{hint}")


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
