"""Random edits of real annotation files: every read is a table or one ``CladDataError``.

Hypothesis flips, inserts and deletes bytes in one file of the tiny CrossTask, COIN and NIV
samples (``tests/data/ingest``, copies of the shared fixtures' formats) and runs the reader.
Byte edits mostly break the syntax, so a second fuzzer keeps the syntax and replaces one value
(a JSON leaf or container, a csv cell) with an arbitrary one. Any other exception, a message
over several lines, or an error naming no input fails the test. Derandomized, so CI sees the
same examples on every run.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.sources.base import IngestConfig, get_source
from schemas import CladDataError

TINY = Path(__file__).resolve().parents[1] / "data" / "ingest"
FUZZ = settings(
    max_examples=int(os.environ.get("CLAD_FUZZ_EXAMPLES", "150")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
# bytes that steer the parsers (digits, separators, JSON punctuation) and any byte at all
STEER = b'0123456789,.-_eE+\n\r "{}[]:' + b"\xef\xbb\xbf"  # ... and a BOM's bytes
BYTES = st.one_of(st.sampled_from(STEER), st.integers(32, 126), st.integers(0, 255))
EDIT = st.one_of(
    st.tuples(st.just("flip"), st.floats(0, 1, exclude_max=True), BYTES),
    st.tuples(st.just("insert"), st.floats(0, 1), BYTES),
    st.tuples(st.just("delete"), st.floats(0, 1, exclude_max=True), st.integers(1, 8)),
)


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**12)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.sampled_from(["1", "99999", "0", "-1", "1_0", "nan", "²", "", "training"]),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=6,
)
CELLS = st.text(max_size=10) | st.sampled_from(["1_0", "nan", "inf", "-1", "1e999", "٣", "", "1,2"])


def _nodes(value, path=()):
    """Every (path, value) inside a parsed JSON document, the root included."""
    yield path, value
    items = (
        value.items()
        if isinstance(value, dict)
        else enumerate(value)
        if isinstance(value, list)
        else ()
    )
    for key, child in items:
        yield from _nodes(child, (*path, key))


def replace_value(data: bytes, suffix: str, draw) -> bytes:
    """``data`` with one JSON node or one csv/text cell replaced by a drawn value."""
    if suffix == ".json":
        document = json.loads(data.decode("utf-8-sig"))
        path, _ = draw(st.sampled_from(list(_nodes(document))))
        new = draw(JSON_VALUES)
        if not path:
            return json.dumps(new).encode()
        parent = document
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = new
        return json.dumps(document).encode()
    rows = [line.split(",") for line in data.decode().split("\n")]
    row = draw(st.integers(0, len(rows) - 1))
    rows[row][draw(st.integers(0, len(rows[row]) - 1))] = draw(CELLS)
    return "\n".join(",".join(cells) for cells in rows).encode()


def mutate(data: bytes, edits: list[tuple]) -> bytes:
    """Apply ``edits`` in order; positions are fractions of the current length."""
    out = bytearray(data)
    for kind, where, value in edits:
        at = int(where * len(out))
        if kind == "flip" and out:
            out[min(at, len(out) - 1)] = value
        elif kind == "insert":
            out[at:at] = bytes([value])
        elif kind == "delete":
            del out[at : at + value]
    return bytes(out)


class Sample:
    """A private copy of one tiny dataset; ``read`` runs the reader with one file replaced."""

    def __init__(self, dataset: str, split: str, tmp: Path):
        self.dataset, self.split = dataset, split
        self.root = Path(shutil.copytree(TINY / dataset, tmp / dataset))
        self.files = sorted(p.relative_to(self.root) for p in self.root.rglob("*") if p.is_file())
        self.names = {p.name for p in self.root.rglob("*")} | {self.root.name}

    def read(self, rel: Path, data: bytes):
        path = self.root / rel
        original = path.read_bytes()
        path.write_bytes(data)
        try:
            return get_source(self.dataset).read(IngestConfig(self.dataset, self.root, self.split))
        finally:
            path.write_bytes(original)

    def original(self, rel: Path) -> bytes:
        return (self.root / rel).read_bytes()

    def check(self, rel: Path, data: bytes) -> None:
        try:
            ingested = self.read(rel, data)
        except CladDataError as exc:
            message = str(exc)
            assert "\n" not in message and "\r" not in message, message
            assert Path(exc.path).name in self.names, message  # names one of the inputs
        else:
            assert ingested.videos.num_rows > 0 and ingested.steps.num_rows > 0


SAMPLES = {  # name -> (dataset, split): COIN twice, its two layouts are read differently
    "crosstask": ("crosstask", "official"),
    "coin-official": ("coin", "official"),
    "coin-pdpp": ("coin", "pdpp"),
    "niv": ("niv", "pdpp"),
}


@pytest.fixture(scope="module")
def samples(tmp_path_factory) -> dict[str, Sample]:
    return {
        name: Sample(dataset, split, tmp_path_factory.mktemp(name))
        for name, (dataset, split) in SAMPLES.items()
    }


def test_every_sample_reads_cleanly_unedited(samples):
    for sample in samples.values():
        assert sample.read(sample.files[0], (sample.root / sample.files[0]).read_bytes())


@pytest.mark.parametrize("name", sorted(SAMPLES))
@FUZZ
@given(data=st.data())
def test_fuzzed_annotation_file_is_a_table_or_one_error(samples, name, data):
    sample = samples[name]
    rel = data.draw(st.sampled_from(sample.files), label="file")
    edits = data.draw(st.lists(EDIT, min_size=1, max_size=4), label="edits")
    sample.check(rel, mutate(sample.original(rel), edits))


@pytest.mark.parametrize("name", sorted(SAMPLES))
@FUZZ
@given(data=st.data())
def test_one_replaced_value_is_a_table_or_one_error(samples, name, data):
    sample = samples[name]
    rel = data.draw(st.sampled_from(sample.files), label="file")
    sample.check(rel, replace_value(sample.original(rel), rel.suffix, data.draw))
