"""The named curations of a dataset: which split, vocabulary, window settings and transitions a
store holds for it, side by side under one name each (``crosstask``, ``crosstask-schema``).

Shared by both sides: ``clad-data prepare --curation`` builds them, and a protocol
(``clad/protocols``) names the curation its runs read. docs/data.md#curations.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

CURATED = ("crosstask", "coin", "niv")  # fmb has one curation, its own


@dataclass(frozen=True)
class Curation:
    name: str
    suffix: str  # the store's dataset name is DATASET + suffix
    splits: Mapping[str, str]  # DATASET -> ingest --split
    settings: tuple[str, ...]  # windows --setting, each for every horizon
    transitions: str  # transitions --videos: which train videos the graph counts
    vocabularies: Mapping[str, str] = field(default_factory=dict)  # DATASET -> --vocabulary
    text: bool = True  # the text stage (the action embeddings the windows' N_s, N_g hold)
    about: str = ""

    def store_name(self, dataset: str) -> str:
        """The dataset's name in the store for this curation (``ingest --name``)."""
        return f"{dataset}{self.suffix}"


CURATIONS: dict[str, Curation] = {
    "pdpp": Curation(
        "pdpp", "", {"crosstask": "pdpp", "coin": "pdpp", "niv": "pdpp"}, ("pdpp", "kepp"),
        transitions="kept",
        about="PDPP's split lists and 105 merged CrossTask actions; the pdpp and kepp windows; "
        "KEPP's graph from the train videos that have windows",
    ),
    "schema": Curation(
        "schema", "-schema", {"crosstask": "plate", "coin": "schema", "niv": "schema"},
        ("schema",), transitions="features", vocabularies={"crosstask": "schema"}, text=False,
        about="SCHEMA's lists (PlaTe's for CrossTask) and 133 task-steps in its order; its "
        "window rules; its transition matrix from the train videos that have features",
    ),
}  # fmt: skip


def curation(name: str) -> Curation:
    if name not in CURATIONS:
        raise ValueError(f"curation {name!r}: expected one of {', '.join(CURATIONS)}")
    return CURATIONS[name]
