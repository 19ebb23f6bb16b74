"""The names of the manifest's stages: the one place that spells them.

A dataset's ``manifest.json`` records each committed stage under its name. Three stages stand
alone (``ingest``, ``features``, ``transitions``); the others are ``<kind>:<subject>``, one per array or
windows name: ``text:<array>`` (the ``text/<array>`` embeddings), ``windows:<setting>_T<N>``
(the windows table) and ``materialise:<setting>_T<N>`` (the window tensors). Writers commit
them (``pipeline.stages``); readers look them up (``schemas.reader``, ``clad.data.windows``).
"""

from __future__ import annotations

from collections.abc import Iterable

from schemas.layout import windows_name

INGEST = "ingest"
FEATURES = "features"
TRANSITIONS = "transitions"  # the action-pair counts of the train videos (KEPP's graph)
TEXT = "text"
WINDOWS = "windows"
MATERIALISE = "materialise"
STATES = "states"  # states:<name> writes states/<name> (SCHEMA's description features)


def stage_name(kind: str, subject: str) -> str:
    """``text``, ``minilm`` -> ``text:minilm``."""
    return f"{kind}:{subject}"


def split_stage(stage: str) -> tuple[str, str | None]:
    """``text:minilm`` -> (``text``, ``minilm``); ``ingest`` -> (``ingest``, None)."""
    kind, sep, subject = stage.partition(":")
    return kind, subject if sep else None


def text_stage(array: str) -> str:
    """The stage that writes ``text/<array>``."""
    return stage_name(TEXT, array)


def states_stage(name: str) -> str:
    """The stage that writes ``states/<name>`` and the table ``state_descriptions_<name>``."""
    return stage_name(STATES, name)


def windows_stage(setting: str, horizon: int) -> str:
    """The stage that writes the ``windows_<setting>_T<N>`` table (and its drops)."""
    return stage_name(WINDOWS, windows_name(setting, horizon))


def materialise_stage(setting: str, horizon: int) -> str:
    """The stage that writes the ``windows/<setting>_T<N>`` tensors."""
    return stage_name(MATERIALISE, windows_name(setting, horizon))


def subjects(stages: Iterable[str], kind: str) -> list[str]:
    """The subjects of the stages of ``kind`` among ``stages``, sorted (``text``: the arrays)."""
    found = (split_stage(stage) for stage in stages)
    return sorted(subject for k, subject in found if k == kind and subject is not None)
