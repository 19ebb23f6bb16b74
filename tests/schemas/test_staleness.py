"""schemas.staleness: stale links found through the upstream chain."""

from __future__ import annotations

from schemas.staleness import stale_links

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
