"""The source registry: where each dataset's archives live, and what they hold.

It ships as ``data/remote_sources.json`` (``--registry FILE`` reads another of that format): per
dataset its artifacts (URLs, manual copies, provenance, size and sha256 once known) and where
ingest's ``--raw`` and the feature files lie in the unpacked tree.
Details: docs/data.md#real-datasets-fetch-and-prepare.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import Any

from schemas import InputError

REGISTRY_FILE = "remote_sources.json"
KINDS = ("zip", "tar", "file")  # an archive to extract, or one file used as is
# dataset and artifact names become folder and file names under the download directory
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
RESERVED = {"downloads"}  # the download directory's own folder


@dataclass(frozen=True)
class Artifact:
    """One downloadable file of a dataset."""

    dataset: str
    name: str  # e.g. "annotations", "s3d-features"
    file: str  # the file name on disk (whatever the URL calls it)
    kind: str  # one of KINDS
    urls: tuple[str, ...]  # tried in order, after any --mirror
    manual: tuple[str, ...] = ()  # copies a person must fetch (Google Drive, ...), for --from
    size: int | None = None  # bytes, once known
    sha256: str | None = None  # once known; else the lock file's record is the reference
    holds: str = ""  # what is inside, for people
    verified: tuple[str, ...] = ()  # where each URL was found in the peers' public code

    @property
    def key(self) -> str:
        """The artifact's name in messages and in ``clad-sources.lock``."""
        return f"{self.dataset}/{self.name}"


@dataclass(frozen=True)
class DatasetSources:
    """A dataset's artifacts and where its inputs sit once extracted."""

    name: str
    artifacts: tuple[Artifact, ...]
    raw_marker: str | None  # file whose directory is the ingest --raw (None: not a dataset)
    features_dir: str | None  # folder name of the per-video feature files
    horizons: tuple[int, ...]  # the paper's horizons for this dataset


@dataclass(frozen=True)
class Registry:
    """Every dataset the registry knows, by name."""

    datasets: dict[str, DatasetSources]
    source: str  # where the registry was read from (for messages)

    def get(self, name: str) -> DatasetSources:
        if name not in self.datasets:
            known = ", ".join(sorted(self.datasets))
            raise InputError(name, f"not in the source registry (known: {known})", "DATASET")
        return self.datasets[name]


def load_registry(path: Path | None = None) -> Registry:
    """The packaged registry, or the one at ``path``."""
    if path is None:
        text = resources.files("pipeline.fetch").joinpath("data", REGISTRY_FILE).read_text()
        where = f"package pipeline.fetch: data/{REGISTRY_FILE}"
    else:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise InputError(
                path, f"cannot read the registry ({exc.strerror})", "--registry"
            ) from None
        where = str(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(where, f"not JSON: {exc.msg} at line {exc.lineno}") from None
    return parse_registry(data, where)


def parse_registry(data: Any, where: str) -> Registry:
    """Validate a registry document; errors name the key path."""
    datasets = _expect(data, dict, where, "").get("datasets")
    datasets = _expect(datasets, dict, where, "datasets")
    parsed = {name: _dataset(name, entry, where) for name, entry in datasets.items()}
    return Registry(parsed, where)


def _dataset(name: str, entry: Any, where: str) -> DatasetSources:
    key = f"datasets.{name}"
    _check_name(name, where, key)
    entry = _expect(entry, dict, where, key)
    items = _expect(entry.get("artifacts"), list, where, f"{key}.artifacts")
    artifacts = tuple(a for i, item in enumerate(items) for a in _artifacts(name, i, item, where))
    for what in ("file", "name"):
        values = [getattr(a, what) for a in artifacts]
        if len(set(values)) != len(values):
            raise InputError(where, f"two artifacts share a {what}", f"{key}.artifacts")
    horizons = _expect(entry.get("horizons", []), list, where, f"{key}.horizons")
    return DatasetSources(
        name=name,
        artifacts=artifacts,
        raw_marker=entry.get("raw_marker"),
        features_dir=entry.get("features_dir"),
        horizons=tuple(int(h) for h in horizons),
    )


def _artifacts(dataset: str, index: int, item: Any, where: str) -> list[Artifact]:
    """One artifact, or one per file of a ``files`` group (module docstring)."""
    if not isinstance(item, dict) or "files" not in item:
        return [_artifact(dataset, index, item, where)]
    key = f"datasets.{dataset}.artifacts[{index}]"
    files = _expect(item["files"], dict, where, f"{key}.files")
    _expect(item.get("name"), str, where, f"{key}.name")
    base = _expect(item.get("base_url"), str, where, f"{key}.base_url")
    shared = {k: v for k, v in item.items() if k not in ("files", "base_url")}
    out = []
    for path, pinned in files.items():
        if not isinstance(pinned, list) or len(pinned) != 2:
            raise InputError(where, "expected [size, sha256]", f"{key}.files.{path}")
        file = PurePosixPath(path).name
        single = {**shared, "name": f"{item.get('name')}.{file}", "file": file}
        single |= {"urls": [base + path], "size": pinned[0], "sha256": pinned[1]}
        out.append(_artifact(dataset, index, single, where))
    return out


def _artifact(dataset: str, index: int, item: Any, where: str) -> Artifact:
    key = f"datasets.{dataset}.artifacts[{index}]"
    item = _expect(item, dict, where, key)
    for field in ("name", "file", "kind"):
        if not isinstance(item.get(field), str) or not item[field]:
            raise InputError(where, "missing or not a string", f"{key}.{field}")
    if item["kind"] not in KINDS:
        raise InputError(where, f"kind {item['kind']!r} not in {KINDS}", f"{key}.kind")
    _check_name(item["name"], where, f"{key}.name")
    if Path(item["file"]).name != item["file"] or item["file"] in (".", ".."):
        raise InputError(where, "a file name, not a path", f"{key}.file")
    size = item.get("size")
    if size is not None and (type(size) is not int or size < 0):
        raise InputError(where, "not a byte count (an integer >= 0)", f"{key}.size")
    sha = item.get("sha256")
    if sha is not None and (len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha)):
        raise InputError(where, "not a lower-case hex sha256", f"{key}.sha256")
    return Artifact(
        dataset=dataset,
        name=item["name"],
        file=item["file"],
        kind=item["kind"],
        urls=tuple(_expect(item.get("urls", []), list, where, f"{key}.urls")),
        manual=tuple(item.get("manual", [])),
        size=size,
        sha256=sha,
        holds=item.get("holds", ""),
        verified=tuple(item.get("verified", [])),
    )


def _check_name(name: str, where: str, key: str) -> None:
    if not NAME.fullmatch(name) or name in RESERVED:
        raise InputError(
            where, f"{name!r} is not a plain name (letters, digits, _ . -; not downloads)", key
        )


def _expect(value: Any, kind: type, where: str, key: str) -> Any:
    if not isinstance(value, kind):
        raise InputError(where, f"expected a {kind.__name__}", key or "top level")
    return value
