import numpy as np
import pytest

from sgalign_client.fragment import Box, Edge, Fragment, LimitExceeded, Limits, Mesh, Node, ValidationError
from sgalign_client.geometry import transform_fragment, yaw_transform, invert
from sgalign_client.io.fragment_file import dumps_fragment, loads_fragment, read_fragment, write_fragment
from sgalign_client.modalities import parse_modalities


def full_node(i: int = 0) -> Node:
    rng = np.random.default_rng(i)
    return Node(
        id=f"chair_{i}",
        points=rng.random((20, 3)),
        colors=rng.integers(0, 255, (20, 3)),
        mesh=Mesh(vertices=rng.random((4, 3)), faces=np.array([[0, 1, 2], [1, 2, 3]])),
        caption="a red chair",
        referrals=("the chair next to the table",),
        box=Box(center=[1, 2, 0.5], size=[0.5, 0.5, 1.0], yaw=0.2),
        label="chair",
        attributes={"k": "v"},
    )


def test_node_modalities_any_subset():
    assert full_node().modalities == frozenset("PMSTR")
    assert Node(id="t", caption="x").modalities == {"T"}
    with pytest.raises(ValidationError, match="has no modality"):
        Node(id="empty", label="chair")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(points=np.array([[np.nan, 0, 0]])), r'nodes\["chair_3"\].point_cloud: contains NaN'),
        (dict(points=np.array([[np.inf, 0, 0]])), r"point_cloud: contains Inf"),
        (dict(points=np.zeros((3, 2))), r"point_cloud: must have shape \(N, 3\)"),
        (dict(points=np.zeros((0, 3))), r"point_cloud: has 0 rows"),
        (dict(points=np.zeros((2, 3)), colors=np.zeros((3, 3))), r"colors: has 3 rows for 2 points"),
        (dict(points=np.zeros((2, 3)), colors=np.full((2, 3), 300)), r"colors: values out of range"),
        (dict(mesh=Mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))), r"mesh.faces: index out of range"),
        (dict(caption=""), r"caption: must not be empty"),
        (dict(caption="x", referrals="not a list"), r"referrals: must be a list"),
        (dict(box=Box([0, 0, 0], [1, 1, 1]), label=5), r"label: must be a string"),
    ],
)
def test_node_validation_names_node_and_field(kwargs, match):
    with pytest.raises(ValidationError, match=match):
        Node(id="chair_3", **kwargs)


def test_box_validation():
    with pytest.raises(ValidationError, match="size: must not be negative"):
        Box([0, 0, 0], [-1, 1, 1])
    with pytest.raises(ValidationError, match="center: must have 3 values"):
        Box([0, 0], [1, 1, 1])
    centre = np.array([1.0, 2.0, 3.0])
    box = Box(centre, [1, 1, 1])
    centre[0] = np.nan  # the box holds a read-only copy
    assert box.center[0] == 1.0 and not box.center.flags.writeable
    with pytest.raises(ValueError):
        box.center[0] = 5.0
    # an array that already looks checked (read-only float64 of its own) is still checked
    frozen = np.array([np.inf, 0.0, 0.0])
    frozen.setflags(write=False)
    with pytest.raises(ValidationError, match=r"center: contains NaN or Inf"):
        Box(frozen, [1, 1, 1])
    with pytest.raises(ValidationError, match=r'nodes\["n"\].box.size: must not be negative'):
        bad = Box([0, 0, 0], [1, 1, 1])
        object.__setattr__(bad, "size", np.array([1.0, -1.0, 1.0]))  # forced past the constructor
        Node(id="n", box=bad)


def test_fragment_validation():
    a, b = Node(id="a", caption="x"), Node(id="b", caption="y")
    with pytest.raises(ValidationError, match=r'nodes\["a"\].id: duplicate'):
        Fragment(nodes=(a, a))
    with pytest.raises(ValidationError, match=r"edges\[0\].target: unknown node id 'c'"):
        Fragment(nodes=(a, b), edges=(Edge("a", "c", "near"),))
    with pytest.raises(ValidationError, match=r"edges\[0\]: self-loop"):
        Fragment(nodes=(a, b), edges=(Edge("a", "a", "near"),))
    with pytest.raises(ValidationError, match="timestamp: must be finite"):
        Fragment(nodes=(a,), timestamp=float("nan"))


def test_configurable_limits():
    node = Node(id="p", points=np.zeros((100, 3)))
    Fragment(nodes=(node,))
    with pytest.raises(LimitExceeded, match=r'nodes\["p"\].point_cloud: 100 rows exceed the limit of 50'):
        Fragment(nodes=(node,), limits=Limits(max_points=50))
    with pytest.raises(LimitExceeded, match="nodes: 2 nodes exceed"):
        Fragment(nodes=(node, Node(id="q", caption="x")), limits=Limits(max_nodes=1))
    with pytest.raises(LimitExceeded, match=r"caption: 11 characters exceed"):
        Fragment(nodes=(Node(id="q", caption="x" * 11),), limits=Limits(max_string=10))


def test_arrays_are_read_only_copies():
    pts = np.zeros((5, 3), dtype=np.float32)
    node = Node(id="p", points=pts)
    pts[0, 0] = 1.0
    assert node.points[0, 0] == 0.0 and node.points.dtype == np.float32
    with pytest.raises(ValueError):
        node.points[0, 0] = 2.0


def test_fragment_file_round_trips_exactly(tmp_path):
    frag = Fragment(
        nodes=(full_node(0), full_node(1), Node(id="t", caption="only text")),
        edges=(Edge("chair_0", "chair_1", "next to"),),
        map_id="lab", session="robot1", key="k1", frame="odom", timestamp=1700000000.25, attributes={"a": "b"},
    )
    assert loads_fragment(dumps_fragment(frag)) == frag
    path = write_fragment(frag, tmp_path / "f.json")
    back = read_fragment(path)
    assert back == frag and back.nodes[0].points.tobytes() == frag.nodes[0].points.tobytes()


def test_transform_round_trip():
    frag = Fragment(nodes=(full_node(0),))
    T = yaw_transform(1.1, [0.5, -2, 0.3])
    back = transform_fragment(invert(T), transform_fragment(T, frag))
    np.testing.assert_allclose(back.nodes[0].points, frag.nodes[0].points, atol=1e-5)
    np.testing.assert_allclose(back.nodes[0].box.center, frag.nodes[0].box.center, atol=1e-9)
    assert abs(back.nodes[0].box.yaw - frag.nodes[0].box.yaw) < 1e-9


def test_with_modalities_drops_empty_nodes_and_edges():
    frag = Fragment(nodes=(full_node(0), Node(id="t", caption="x")), edges=(Edge("chair_0", "t", "near"),))
    only_p = frag.with_modalities("P")
    assert only_p.node_ids == ["chair_0"] and only_p.edges == () and only_p.modalities == {"P"}
    assert frag.with_modalities("S,T").edges == frag.edges
    assert parse_modalities("P+M,t") == {"P", "M", "T"}
    with pytest.raises(ValueError, match="unknown modalities"):
        parse_modalities("PX")


def test_with_modalities_keeps_the_label_only_with_text_and_attributes_only_with_structure_or_text():
    """The class label is text and the free attributes (colour, material) describe the annotated
    object: a "P only" or "M only" node must not carry them, or a matcher reading them would
    answer a P -> M query with the class name."""
    node = full_node(0).replace(label="chair", attributes={"rgb": "10,20,30"})
    frag = Fragment(nodes=(node,))
    for keep, label, attrs in (("P", None, {}), ("P,M", None, {}), ("M", None, {}), ("P,S", None, {"rgb": "10,20,30"}),
                               ("T", "chair", {"rgb": "10,20,30"}), ("P,M,S,T,R", "chair", {"rgb": "10,20,30"})):
        got = frag.with_modalities(keep).nodes[0]
        assert (got.label, dict(got.attributes)) == (label, attrs), keep
