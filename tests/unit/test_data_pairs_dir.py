"""The pairs folder: writer and loader round trip, layout JSON pairs, errors naming the field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgalign_client.fragment import Box, Fragment, Node, ValidationError
from sgalign_server.data.pairs_dir import load_pairs_dir, write_pairs_dir
from sgalign_server.data.predicted import layout_json
from sgalign_server.data.protocol import make_pairs


def grid(scan: str, n: int = 5) -> Fragment:
    nodes = tuple(Node(id=str(i), box=Box(center=(1.2 * (i % n), 1.2 * (i // n), 0.5), size=(0.8, 0.6, 1.0)), label="chair",
                       attributes={"rgb": "10,20,30"}) for i in range(n * n))
    return Fragment(nodes=nodes, attributes={"scan_id": scan})


def test_round_trip_of_generated_pairs(tmp_path):
    pairs = make_pairs([grid("a"), grid("b")], 3, seed=0)
    write_pairs_dir(pairs, tmp_path)
    loaded = load_pairs_dir(tmp_path)
    assert len(loaded) == len(pairs)
    for a, b in zip(pairs, loaded):
        assert a.correspondences == b.correspondences and a.overlap == b.overlap
        assert a.source == b.source and a.reference == b.reference
        if a.T_ref_from_src is None:
            assert b.T_ref_from_src is None
        else:
            np.testing.assert_array_equal(a.T_ref_from_src, b.T_ref_from_src)


def test_layout_json_pairs_written_by_hand(tmp_path):
    d = tmp_path / "pair_b"
    d.mkdir()
    (d / "source.json").write_text(json.dumps(layout_json(grid("scene0001_00"))))
    (d / "reference.json").write_text(json.dumps(layout_json(grid("scene0001_00", n=3))))
    (d / "truth.json").write_text(json.dumps({"correspondences": [[0, 0], [1, 1]], "overlap": True,
                                              "T_ref_from_src": np.eye(4).tolist()}))
    e = tmp_path / "pair_a"
    e.mkdir()
    for name in ("source.json", "reference.json"):
        (e / name).write_text((d / name).read_text())
    (e / "truth.json").write_text(json.dumps({"correspondences": [], "overlap": False, "T_ref_from_src": None}))
    (tmp_path / "notes").mkdir()  # folders without truth.json are not pairs
    pairs = load_pairs_dir(tmp_path)
    assert [p.scan_id for p in pairs] == ["pair_a", "pair_b"]
    assert pairs[1].correspondences == (("0", "0"), ("1", "1")) and pairs[1].overlap
    assert pairs[0].T_ref_from_src is None and not pairs[0].overlap
    assert len(pairs[1].source.nodes) == 25 and pairs[1].source.nodes[0].box is not None


def test_errors_name_the_field(tmp_path):
    d = tmp_path / "p"
    d.mkdir()
    (d / "source.json").write_text(json.dumps(layout_json(grid("s"))))
    (d / "reference.json").write_text(json.dumps(layout_json(grid("s"))))
    (d / "truth.json").write_text(json.dumps({"correspondences": [["0", "999"]], "overlap": True}))
    with pytest.raises(ValidationError, match=r"correspondences\[0\]"):
        load_pairs_dir(tmp_path)
    (d / "truth.json").write_text(json.dumps({"correspondences": [], "overlap": True, "T_ref_from_src": [[1, 0], [0, 1]]}))
    with pytest.raises(ValidationError, match="T_ref_from_src"):
        load_pairs_dir(tmp_path)
    (d / "source.npz").write_bytes(b"")
    with pytest.raises(ValidationError, match="exactly one source"):
        load_pairs_dir(tmp_path)
