"""Derivers on a hand-made room: structure edges, referrals, captions, real text."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sgalign_client import geometry
from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_server.data.colour_names import colour_name
from sgalign_server.data.derive import (attach_real_text, derive_captions, derive_referrals, derive_structure_edges,
                                        size_class)


def room() -> Fragment:
    def n(i, label, c, s, rgb="120,80,40"):
        return Node(id=i, box=Box(center=c, size=s), label=label, attributes={"rgb": rgb})
    nodes = [
        n("floor", "floor", (0, 0, -0.05), (6, 6, 0.1), "90,90,90"),
        n("wall", "wall", (0, 3.05, 1.25), (6, 0.1, 2.5), "230,230,230"),
        n("desk", "desk", (0, 0, 0.375), (1.2, 0.6, 0.75)),
        n("lamp", "lamp", (0.35, 0.05, 0.95), (0.2, 0.2, 0.4), "220,200,40"),
        n("book", "book", (-0.3, 0, 0.77), (0.2, 0.3, 0.04), "200,30,30"),
        n("bed", "bed", (0, 2, 0.3), (1.6, 2.0, 0.6)),
        n("pillow", "pillow", (0.1, 2.7, 0.7), (0.5, 0.3, 0.2), "250,250,250"),
        n("chair1", "chair", (-2, -2, 0.45), (0.5, 0.5, 0.9)),
        n("chair2", "chair", (2, -2, 0.45), (0.5, 0.5, 0.9)),
        n("chair3", "chair", (0, -0.8, 0.45), (0.5, 0.5, 0.9)),
        n("picture", "picture", (2, 2.98, 1.6), (0.6, 0.04, 0.4), "30,60,200"),
    ]
    return Fragment(nodes=tuple(nodes), attributes={"scan_id": "room"})


def rels(frag):
    return {(e.source, e.relation, e.target) for e in frag.edges}


def test_structure_edges_support_contact_and_neighbours():
    g = derive_structure_edges(room(), k_nearest=2)
    r = rels(g)
    assert ("lamp", "standing on", "desk") in r
    assert ("book", "lying on", "desk") in r
    assert ("desk", "standing on", "floor") in r and ("chair1", "standing on", "floor") in r
    assert ("pillow", "standing on", "bed") in r
    assert ("picture", "attached to", "wall") in r
    assert any(rel == "close by" and s == "chair3" for s, rel, _ in r)
    assert g.attributes["derived"] == "S"
    assert all(e.source != e.target for e in g.edges)
    kept = room().replace(edges=(Edge("lamp", "desk", "on"),))
    assert derive_structure_edges(kept) is kept  # given edges are never replaced silently
    assert rels(derive_structure_edges(kept, k_nearest=2, overwrite=True)) == r


def test_structure_edges_are_invariant_to_a_yaw_quarter_turn():
    f = room()  # no exact distance ties in this room: those would break by rounding
    T = geometry.yaw_transform(math.pi / 2, (1.0, -2.0, 0.5))
    assert rels(derive_structure_edges(f)) == rels(derive_structure_edges(geometry.transform_fragment(T, f)))


def test_referrals_are_view_independent_and_deterministic():
    a = derive_referrals(room(), np.random.default_rng(0), per_node=3)
    b = derive_referrals(room(), np.random.default_rng(0), per_node=3)
    c = derive_referrals(room(), np.random.default_rng(1), per_node=3)
    assert [n.referrals for n in a.nodes] == [n.referrals for n in b.nodes]
    assert [n.referrals for n in a.nodes] != [n.referrals for n in c.nodes]
    assert a.attributes["derived"] == "R"
    words = " ".join(s for n in a.nodes for s in n.referrals)
    for bad in (" left", " right of", "in front", "behind"):
        assert bad not in words
    lamp = " ".join(" ".join(derive_referrals(room(), np.random.default_rng(s), per_node=10).node("lamp").referrals)
                    for s in range(5))
    assert "desk" in lamp
    chair3 = " ".join(" ".join(derive_referrals(room(), np.random.default_rng(s), per_node=10).node("chair3").referrals)
                      for s in range(5))
    assert "closest" in chair3 or "nearest" in chair3  # the chair nearest the desk among three chairs
    assert all(len(n.referrals) <= 3 for n in a.nodes)


def test_captions_from_label_colour_and_size():
    g = derive_captions(room(), np.random.default_rng(0))
    assert g.attributes["derived"] == "T"
    bed = g.node("bed").caption
    assert "bed" in bed and "brown" in bed and "large" in bed
    assert "yellow" in g.node("lamp").caption and "small" in g.node("lamp").caption
    caps = {derive_captions(room(), np.random.default_rng(s)).node("desk").caption for s in range(10)}
    assert len(caps) > 1  # templates vary
    assert colour_name((250, 250, 250)) == "white" and colour_name((20, 60, 220)) == "blue"
    assert size_class(np.array([0.1, 0.1, 0.1])) == "tiny" and size_class(np.array([3.0, 1.0, 1.0])) == "huge"
    points = Node(id="p", points=np.zeros((5, 3)) + [[0, 0, 0], [0.4, 0, 0], [0, 0.4, 0], [0, 0, 0.4], [0.1, 0.1, 0.1]],
                  colors=np.tile([200, 20, 20], (5, 1)), label="box")
    cap = derive_captions(Fragment(nodes=(points,)), np.random.default_rng(0)).node("p").caption
    assert "red" in cap and "small" in cap


def test_attach_real_text_all_forms():
    text = {("room", "bed"): ["this is a big bed. it is under the pillow."], ("other", "bed"): ["wrong scan"]}
    g = attach_real_text(room(), text, as_caption=True)
    assert g.node("bed").referrals == ("this is a big bed. it is under the pillow.",)
    assert g.node("bed").caption == "this is a big bed. it is under the pillow."
    assert g.node("desk").referrals == ()
    assert g.attributes["real_text"] == "R,T" and "derived" not in g.attributes
    nested = attach_real_text(room(), {"room": {"bed": ["nested"]}})
    assert nested.node("bed").referrals == ("nested",)
    with pytest.raises(TypeError, match="text"):
        attach_real_text(room(), ["not", "a", "mapping"])


def test_small_fragments_get_no_self_loops():
    two = Fragment(nodes=room().nodes[7:9])
    g = derive_structure_edges(two, k_nearest=3)
    assert {(e.source, e.target) for e in g.edges} == {("chair1", "chair2"), ("chair2", "chair1")}
    one = Fragment(nodes=room().nodes[:1])
    assert derive_structure_edges(one).edges == ()
    assert derive_referrals(one, np.random.default_rng(0)).node("floor").referrals == ()


def test_referrals_prefer_anchors_that_name_one_object():
    for seed in range(6):
        g = derive_referrals(room(), np.random.default_rng(seed), per_node=1)
        for nid in ("chair1", "chair2", "lamp"):
            (only,) = g.node(nid).referrals
            assert "floor" not in only, (seed, nid, only)
