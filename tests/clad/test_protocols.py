"""Named protocols: every shipped one parses and cites a source for every value; the paper's
inherits each baseline's selection; a protocol is a layer of the config builder whose values
--dry-run cites beside what they replaced; the selection's period and ties."""

from __future__ import annotations

import re

import numpy as np
import pytest

from clad.config import ConfigError, resolve
from clad.evaluation.metrics import schema_miou
from clad.protocols import epoch_steps, load_protocol, parse_protocol, protocol_names
from clad.training.loop import _better

PEERS = ("pdpp", "actiondiffusion", "kepp", "schema")
CITE = re.compile(r"L\d+")  # a file's line in the peer's repository or in the paper


def test_every_protocol_is_shipped_and_cites_every_value():
    assert set(protocol_names()) == {*PEERS, "clad-paper", "fair"}
    for name in protocol_names():
        protocol = load_protocol(name)
        assert protocol.about and protocol.fixes
        for key, fixed in protocol.fixes.items():
            assert fixed.source, (name, key)
            if name in PEERS or name == "clad-paper":
                assert CITE.search(fixed.source) or "README" in fixed.source, (name, key)
    for name in PEERS:  # a peer's protocol: its code at a pinned commit, and its published numbers
        protocol = load_protocol(name)
        assert re.fullmatch(r"[\w-]+/[\w-]+@[0-9a-f]{10}", protocol.peer or ""), name
        assert protocol.method == name and {"curation", "select", "gt_ends"} <= set(protocol.fixes)
    assert load_protocol("schema").published["crosstask"].values[3] == {
        "sr": 31.83, "macc": 57.31, "miou_schema": 78.33,
    }  # fmt: skip
    assert load_protocol("kepp").datasets == ("crosstask",)  # no COIN / NIV settings in its code


def test_the_papers_protocol_takes_each_baselines_own_selection_and_gives_it_the_ends():
    paper = load_protocol("clad-paper")
    pdpp, schema = paper.for_method("pdpp"), paper.for_method("schema")
    assert (pdpp.get("select"), pdpp.get("select_every"), pdpp.get("select_ties")) == (
        "test-peer", "1000 steps", "macc",
    )  # fmt: skip
    assert (schema.get("select_every"), schema.get("select_ties")) == ("1 epochs", "none")
    assert pdpp.get("gt_ends") and schema.get("gt_ends") and schema.store_dataset("coin") == "coin"
    assert schema.get("setting") == "kepp"  # every baseline on KEPP's curation (L267)
    clad, random = paper.for_method("clad"), paper.for_method("random")
    assert not clad.get("gt_ends") and clad.get("select") == "val" and not random.get("gt_ends")
    own = load_protocol("schema").for_method("schema")
    assert own.store_dataset("crosstask") == "crosstask-schema" and own.get("setting") == "schema"
    assert load_protocol("fair").for_method("kepp").get("gt_ends") == "both"


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("colour = 1", "unknown key 'colour'"),
        ("[fixes]\nselect = 'test-peer'", r"fixes.select: expected \{ value = \.\.\., source"),
        ("[fixes]\nselect = { value = 'best', source = 'x' }", "fixes.select: expected one of"),
        ("[fixes]\ngt_ends = { value = 'no', source = 'x' }", "gt_ends: expected true, false"),
        ("[fixes]\nselect_every = { value = '5 days', source = 'x' }", "'N steps' or 'N epochs'"),
        ("[fixes]\nseeds = { value = 1, source = 'x' }", "fixes.seeds: unknown key"),
        ("[published.crosstask]\n3 = { sr = 1.0 }", "published.crosstask: needs its source"),
    ],
)
def test_a_bad_protocol_is_one_line_naming_the_key(text, error):
    with pytest.raises(ConfigError, match=error):
        parse_protocol(text, "mine")


def test_a_protocol_is_a_layer_after_the_options_and_before_set():
    base = {"data": {"store": "s.zarr", "dataset": "crosstask", "setting": "kepp", "horizon": 3}}
    resolved = resolve("schema", "tiny", None, None, (), base, "schema")
    config, sources = resolved.config, resolved.sources
    assert (config.data.dataset, config.data.setting, config.protocol) == (
        "crosstask-schema", "schema", "schema",
    )  # fmt: skip
    assert (config.train.select, config.train.eval_every_epochs) == ("test-peer", 1)
    assert sources["train.select"].startswith("protocol schema: main.py:L433")
    assert resolved.replaced["data.setting"] == ("kepp", "option")  # shown beside by --dry-run
    over = resolve("schema", "tiny", None, None, ("train.select=val",), base, "schema")
    assert over.config.train.select == "val" and over.sources["train.select"] == "--set"
    with pytest.raises(ConfigError, match="unknown 'mine'"):
        resolve("clad", "tiny", None, None, (), base, "mine")


def test_the_selection_period_in_epochs_and_the_peers_ties():
    assert epoch_steps(12_255, 256) == 48  # SCHEMA's CrossTask T = 3 epoch (docs/recipes.md)
    assert epoch_steps(10, 256) == 1
    best = {"test_sr": 20.0, "test_macc": 50.0}
    tie = {"test_sr": 20.0, "test_macc": 50.0}
    assert _better(tie, best, "test-peer", "macc")  # PDPP's save_max: the later one wins
    assert not _better({**tie, "test_macc": 49.0}, best, "test-peer", "macc")
    assert not _better(tie, best, "test-peer", "none")  # SCHEMA: a strictly higher SR only
    assert _better({**tie, "test_sr": 21.0}, best, "test-peer", "none")


def test_schemas_miou_is_a_bitwise_iou_of_the_ids():
    pred, gt = np.array([[1, 2, 3], [4, 4, 4]]), np.array([[1, 2, 2], [4, 4, 4]])
    # window 0: AND 1 + 2 + 2 = 5, OR 1 + 2 + 3 = 6; window 1: equal
    assert schema_miou(pred, gt) == pytest.approx((5 / 6 * 100 + 100) / 2, abs=1e-4)
