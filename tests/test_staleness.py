"""schemas.staleness: manifests read without pipeline; stale links found through upstreams."""

from __future__ import annotations

import json

import pytest

from schemas import StoreError
from schemas.staleness import parse_manifest, stale_links

STAGES = {
    "ingest": {"digest": "i1"},
    "features": {"digest": "f2", "upstream": {"ingest": "i1"}},
    "text": {"digest": "t1", "upstream": {"ingest": "i0"}},  # ingest re-run since
    "materialise:kepp_T3": {"digest": "m1", "upstream": {"features": "f1", "text": "t1"}},
    "materialise:kepp_T4": {"digest": "m2", "upstream": {"features": "f2", "windows": "w1"}},
}


def test_stale_links_follow_the_upstream_chain():
    links = stale_links(STAGES, "materialise:kepp_T3")
    assert [(x.stage, x.upstream, x.current) for x in links] == [
        ("materialise:kepp_T3", "features", "f2"),
        ("text", "ingest", "i1"),  # through text, whose own link is current
    ]
    assert links[0].field == "stages.materialise:kepp_T3.upstream.features"
    assert str(links[0]) == "stage 'materialise:kepp_T3' was built from features f1, now f2"
    (gone,) = stale_links(STAGES, "materialise:kepp_T4")
    assert str(gone).endswith("built from windows w1, no longer committed")
    assert stale_links(STAGES, "features") == []


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"stages": {"ingest": {"dig', r"m.json \[stages\]: unreadable manifest"),
        ("[1, 2]", r"m.json \[stages\]: manifest has no 'stages' table"),
        ('{"stages": {"ingest": {}}}', r"m.json \[stages.ingest.digest\]: stage record"),
        ('{"stages": {"a": {"digest": "x", "upstream": 3}}}', r"\[stages.a.upstream\]"),
    ],
)
def test_bad_manifests_are_store_errors(text, message):
    with pytest.raises(StoreError, match=message):
        parse_manifest(text, "m.json")
    assert parse_manifest(json.dumps({"stages": STAGES}), "m.json") == STAGES
