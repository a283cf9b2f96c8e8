"""The non-learned baseline: a FragmentEncoder, invariant to yaw + translation, and its geometric check."""

from __future__ import annotations

import numpy as np
import pytest

from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_client.geometry import transform_fragment, yaw_transform
from sgalign_server.encoding import FragmentEncoder
from sgalign_server.matching.baseline import BaselineEncoder, geometric_check
from sgalign_server.matching.metrics import registration_error, sgaligner_ranks
from sgalign_server.matching.similarity import cosine_similarity


def room(seed: int = 0) -> Fragment:
    """Six objects: boxes, some with coloured points, labels, captions and referrals."""
    rng = np.random.default_rng(seed)
    specs = [("table", (1.0, 2.0, 0.4), (1.6, 0.9, 0.8)), ("chair", (0.0, 2.2, 0.45), (0.5, 0.5, 0.9)),
             ("chair", (2.1, 1.8, 0.45), (0.5, 0.5, 0.9)), ("lamp", (-1.5, -1.0, 0.8), (0.3, 0.3, 1.6)),
             ("bed", (3.0, -2.0, 0.3), (2.0, 1.6, 0.6)), ("shelf", (-2.5, 2.5, 1.0), (0.4, 1.2, 2.0))]
    nodes = []
    for i, (label, c, s) in enumerate(specs):
        c, s = np.asarray(c), np.asarray(s)
        kw = {}
        if i % 2 == 0:
            kw["points"] = (c + (rng.random((200, 3)) - 0.5) * s).astype(np.float32)
            kw["colors"] = rng.integers(0, 255, (200, 3)).astype(np.uint8)
        else:
            kw["attributes"] = {"rgb": f"{40 * i},{100},{200 - 30 * i}"}
        nodes.append(Node(id=f"{label}_{i}", box=Box(center=c, size=s), label=label,
                          caption=f"a {label} in the room", referrals=(f"the {label} near the wall",), **kw))
    edges = (Edge("chair_1", "table_0", "next to"), Edge("lamp_3", "bed_4", "near"))
    return Fragment(nodes=tuple(nodes), edges=edges, frame="room")


def test_is_a_fragment_encoder_with_unit_rows():
    enc = BaselineEncoder()
    assert isinstance(enc, FragmentEncoder)
    assert (enc.name, enc.version) == ("baseline", "baseline-2")
    emb = enc.encode(room())
    assert emb.shape == (6, enc.dim) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    assert [e.shape for e in enc.encode_many([room(), room(1)])] == [(6, enc.dim)] * 2


@pytest.mark.parametrize("yaw,t", [(0.0, (0, 0, 0)), (1.3, (2.0, -1.0, 0.5)), (4.0, (-2.0, 2.0, -2.0))])
def test_invariant_to_yaw_and_translation(yaw, t):
    enc = BaselineEncoder()
    frag = room()
    moved = transform_fragment(yaw_transform(yaw, t), frag)
    np.testing.assert_allclose(enc.encode(moved), enc.encode(frag), atol=2e-3)


def test_distinguishes_objects_and_uses_the_hints():
    enc = BaselineEncoder()
    frag = room()
    emb = enc.encode(frag)
    ranks = sgaligner_ranks(emb, emb, [[i, i] for i in range(6)])
    # Each node's twin is its own copy in the reference: rank 1 unless another source node ties.
    assert (ranks == 1).all()
    no_label = BaselineEncoder(use_label=False).encode(frag)
    assert not np.allclose(no_label, emb)


def test_geometric_check_registers_and_rejects_an_inconsistent_match():
    enc = BaselineEncoder()
    src = room()
    T = yaw_transform(0.7, (1.0, -0.5, 0.0))
    ref = transform_fragment(T, src)
    sim = cosine_similarity(enc.encode(src), enc.encode(ref))
    sim[0, :] = 0.0
    sim[0, 4] = 2.0  # force a wrong mutual match: table -> bed
    sim[:, 4] = np.minimum(sim[:, 4], 0.0)
    sim[0, 4] = 2.0
    check = geometric_check(src, ref, sim)
    assert check.registration is not None
    pairs = {(m.source, m.reference) for m in check.candidates}
    assert (0, 4) in pairs
    assert (0, 4) not in {(m.source, m.reference) for m in check.verified}
    centroids = np.array([n.box.center for n in src.nodes])
    assert registration_error(check.registration.T, T, centroids).success


def test_a_mesh_alone_gives_size_height_and_shape_that_match_its_scan():
    """A CAD mesh with no box, points, label or attributes still gets the geometry blocks, from
    samples of its surface; a box-shaped object's mesh lands nearer its own scan than a
    differently sized object's mesh, in any frame."""
    from sgalign_client.fragment import Mesh

    def cuboid(centre, size):
        corners = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)]) * size + centre
        faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        return Mesh(vertices=corners.astype(np.float32), faces=faces.astype(np.int32))

    rng = np.random.default_rng(0)
    specs = [((0.0, 0.0, 0.4), (1.6, 0.9, 0.8)), ((2.0, 1.0, 0.8), (0.3, 0.3, 1.6)), ((-2.0, 1.0, 1.0), (0.4, 1.2, 2.0))]
    scans = Fragment(nodes=tuple(
        Node(id=f"p{i}", points=(np.asarray(c) + (rng.random((300, 3)) - 0.5) * s).astype(np.float32))
        for i, (c, s) in enumerate(specs)), frame="scan")
    meshes = transform_fragment(yaw_transform(0.9, (1.0, -2.0, 0.0)), Fragment(
        nodes=tuple(Node(id=f"m{i}", mesh=cuboid(np.asarray(c), np.asarray(s))) for i, (c, s) in enumerate(specs)),
        frame="cad"))
    enc = BaselineEncoder()
    src, ref = enc.encode(scans), enc.encode(meshes)
    assert (np.linalg.norm(ref, axis=1) > 0.99).all()  # baseline-1 gave a mesh-only node a zero row
    sim = cosine_similarity(src, ref)
    assert (sim.argmax(axis=1) == np.arange(3)).all(), sim
