"""Hypothesis strategies for fuzzing every MapService RPC, and the harness that runs one case.

A case is (method, payload): a protobuf request (random, often malformed: NaN/Inf, wrong byte
lengths, huge counts, unknown ids, empty everything), a list of chunks for the client stream, or
raw bytes sent with identity serializers (truncated or flipped serializations, random bytes,
invalid UTF-8 in string fields). Used by tests/e2e/test_fuzz.py (a short run) and
benchmarks/fuzz_rpc.py (10,000 calls).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import grpc
import numpy as np
from hypothesis import strategies as st

from sgalign.v1 import fragment_pb2 as fpb, map_service_pb2 as pb

SERVICE = "/sgalign.v1.MapService/"
#: The documented status codes of the contract (no auth in the fuzz server).
ALLOWED = frozenset({grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
                     grpc.StatusCode.ALREADY_EXISTS, grpc.StatusCode.RESOURCE_EXHAUSTED})
KIND = {  # method -> (request class, "unary" | "server_stream" | "client_stream")
    "UploadFragment": (pb.UploadFragmentRequest, "unary"),
    "UploadFragmentStream": (pb.UploadFragmentChunk, "client_stream"),
    "MatchNodes": (pb.MatchNodesRequest, "unary"),
    "ScoreOverlap": (pb.ScoreOverlapRequest, "unary"),
    "AlignFragments": (pb.AlignFragmentsRequest, "unary"),
    "GetUnifiedGraph": (pb.GetUnifiedGraphRequest, "server_stream"),
    "ListMaps": (pb.ListMapsRequest, "unary"),
    "ListSessions": (pb.ListSessionsRequest, "unary"),
    "ListFragments": (pb.ListFragmentsRequest, "unary"),
    "GetFragment": (pb.GetFragmentRequest, "unary"),
    "DeleteFragment": (pb.DeleteFragmentRequest, "unary"),
    "DeleteSession": (pb.DeleteSessionRequest, "unary"),
}
HUGE = (2**32 - 1, 2**31, 10**9, 10**7)
LONG = "x" * 3000  # over the default string limit

# -- values -------------------------------------------------------------------------------------
floats = st.one_of(st.floats(width=32), st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38]),
                   st.floats(-10, 10, width=32))
doubles = st.one_of(st.floats(), st.sampled_from([math.nan, math.inf, -math.inf, 1e308]), st.floats(-10, 10))
names = st.one_of(st.sampled_from(["lab", "map1", "robot1", "r2", "", " ", "\t", "a/b", "ünï", LONG]),
                  st.text(max_size=20), st.text(alphabet=st.characters(codec="utf-8"), max_size=8))
maps = st.sampled_from(["lab", "map1", "", "other"])
ids = st.one_of(st.integers(0, 60).map(str), st.sampled_from(["", "-1", "1e3", " 7", "9" * 30, "abc", "0x10", "²", "٣", "1²"]),
                st.text(max_size=12))
counts = st.one_of(st.integers(0, 40), st.sampled_from(HUGE))


@st.composite
def packed(draw, dtype: str, width: int, rows: int) -> bytes:  # noqa: ANN001
    how = draw(st.sampled_from(["exact", "exact", "random", "short", "empty"]))
    if how == "exact":
        ints = st.integers(0, 255) if dtype == "<u1" else st.integers(-5, 60)
        values = draw(st.lists(floats if dtype == "<f4" else ints, min_size=rows * width,
                               max_size=rows * width))
        return np.asarray(values, dtype=dtype).tobytes()
    if how == "random":
        return draw(st.binary(max_size=400))
    if how == "short":
        return b"\x00" * max(0, rows * width * np.dtype(dtype).itemsize - draw(st.integers(1, 7)))
    return b""


@st.composite
def point_clouds(draw) -> fpb.PointCloud:  # noqa: ANN001
    n = draw(counts)
    rows = min(n, 40)
    rgb = draw(st.one_of(st.just(b""), packed("<u1", 3, rows), st.binary(max_size=50)))
    return fpb.PointCloud(num_points=n, xyz=draw(packed("<f4", 3, rows)), rgb=rgb)


@st.composite
def meshes(draw) -> fpb.Mesh:  # noqa: ANN001
    nv, nf = draw(counts), draw(counts)
    return fpb.Mesh(num_vertices=nv, vertices=draw(packed("<f4", 3, min(nv, 40))), num_faces=nf,
                    faces=draw(packed("<i4", 3, min(nf, 40))))


@st.composite
def boxes(draw) -> fpb.Box:  # noqa: ANN001
    return fpb.Box(center=draw(st.lists(doubles, max_size=5)), size=draw(st.lists(doubles, max_size=5)),
                   yaw=draw(doubles))


@st.composite
def nodes(draw, i: int) -> fpb.Node:  # noqa: ANN001
    node = fpb.Node(id=draw(st.one_of(st.just(f"n{i}"), names)))
    if draw(st.booleans()):
        node.point_cloud.CopyFrom(draw(point_clouds()))
    if draw(st.integers(0, 3)) == 0:
        node.mesh.CopyFrom(draw(meshes()))
    if draw(st.booleans()):
        node.caption = draw(st.one_of(st.sampled_from(["a red chair", "", "a lamp"]), names))
    node.referrals.extend(draw(st.lists(names, max_size=draw(st.sampled_from([3, 3, 80])))))
    if draw(st.booleans()):
        node.box.CopyFrom(draw(boxes()))
    if draw(st.booleans()):
        node.label = draw(names)
    node.attributes.update(draw(st.dictionaries(names, names, max_size=3)))
    return node


@st.composite
def fragments(draw) -> fpb.Fragment:  # noqa: ANN001
    n = draw(st.sampled_from([0, 1, 2, 3, 5, 8]))
    msg = fpb.Fragment(map_id=draw(maps), session=draw(st.sampled_from(["r1", "r2", ""])),
                       key=draw(st.one_of(st.just(""), st.integers(0, 20).map(str))), frame=draw(names),
                       timestamp=draw(doubles))
    msg.nodes.extend(draw(nodes(i)) for i in range(n))
    keys = [x.id for x in msg.nodes] + ["ghost", ""]
    for _ in range(draw(st.integers(0, 6))):
        msg.edges.add(source=draw(st.sampled_from(keys)), target=draw(st.sampled_from(keys)), relation=draw(names))
    return msg


@st.composite
def valid_fragments(draw) -> fpb.Fragment:  # noqa: ANN001
    """Well-formed fragments, so that uploads succeed and queries find something."""
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    msg = fpb.Fragment(map_id=draw(maps.filter(bool)), session=draw(st.sampled_from(["r1", "r2"])),
                       key=draw(st.one_of(st.just(""), st.integers(0, 30).map(lambda k: f"k{k}"))))
    for i in range(draw(st.integers(1, 6))):
        pts = (rng.random((16, 3)) * 2).astype("<f4")
        node = msg.nodes.add(id=f"n{i}", caption=f"a {['red', 'blue'][i % 2]} chair {i}")
        node.point_cloud.CopyFrom(fpb.PointCloud(num_points=16, xyz=pts.tobytes()))
        node.box.CopyFrom(fpb.Box(center=[float(i), 0.0, 0.5], size=[1.0, 1.0, 1.0]))
    return msg


def queries() -> st.SearchStrategy:
    return st.one_of(st.just(pb.FragmentQuery()), ids.map(lambda f: pb.FragmentQuery(fragment_id=f)),
                     st.one_of(fragments(), valid_fragments()).map(lambda f: pb.FragmentQuery(fragment=f)))


scopes = st.builds(lambda m, s, f: pb.Scope(map_id=m, sessions=s, fragment_ids=f), maps,
                   st.lists(st.sampled_from(["r1", "r2", "", "zz"]), max_size=3), st.lists(ids, max_size=3))
uints = st.one_of(st.integers(0, 20), st.sampled_from(HUGE))


@st.composite
def stream_chunks(draw) -> list:  # noqa: ANN001
    data = draw(st.one_of(valid_fragments(), fragments())).SerializeToString()
    how = draw(st.sampled_from(["good", "lie_total", "no_header", "two_headers", "bad_hash", "garbage", "empty"]))
    header = pb.UploadHeader(map_id=draw(maps), session=draw(st.sampled_from(["", "r1"])), total_bytes=len(data))
    if how == "lie_total":
        header.total_bytes = draw(st.sampled_from([0, 1, len(data) + 1, 2**63]))
    if how == "bad_hash":
        header.sha256 = draw(st.sampled_from(["00" * 32, "zz", "x" * 2000]))
    if how == "garbage":
        data = draw(st.binary(max_size=300))
        header.total_bytes = len(data)
    step = draw(st.integers(1, 512))
    chunks = [pb.UploadFragmentChunk(data=data[i:i + step]) for i in range(0, len(data), step)]
    if how == "no_header":
        return chunks
    if how == "two_headers":
        chunks.insert(draw(st.integers(0, len(chunks))), pb.UploadFragmentChunk(header=header))
    if how == "empty":
        return []
    return [pb.UploadFragmentChunk(header=header)] + chunks


def requests() -> st.SearchStrategy:
    """(method, request message or list of chunks)."""
    opt = st.one_of(st.none(), doubles)

    def with_min(msg, v):  # noqa: ANN001, ANN202
        if v is not None:
            msg.min_similarity = v
        return msg

    return st.one_of(
        st.tuples(st.just("UploadFragment"), st.one_of(fragments(), valid_fragments(), valid_fragments()).map(
            lambda f: pb.UploadFragmentRequest(fragment=f))),
        st.tuples(st.just("UploadFragment"), st.just(pb.UploadFragmentRequest())),
        st.tuples(st.just("UploadFragmentStream"), stream_chunks()),
        st.tuples(st.just("MatchNodes"), st.builds(lambda q, s, k, m: with_min(pb.MatchNodesRequest(
            query=q, scope=s, top_k=k), m), queries(), scopes, uints, opt)),
        st.tuples(st.just("ScoreOverlap"), st.builds(lambda q, s, k: pb.ScoreOverlapRequest(
            query=q, scope=s, max_results=k), queries(), scopes, uints)),
        st.tuples(st.just("AlignFragments"), st.builds(lambda a, b, m: with_min(pb.AlignFragmentsRequest(
            source_fragment_id=a, reference_fragment_id=b), m), ids, ids, opt)),
        st.tuples(st.just("GetUnifiedGraph"), st.builds(lambda m, p: pb.GetUnifiedGraphRequest(map_id=m, page_size=p),
                                                         st.one_of(maps, names), uints)),
        st.tuples(st.just("ListMaps"), st.just(pb.ListMapsRequest())),
        st.tuples(st.just("ListSessions"), st.builds(lambda m: pb.ListSessionsRequest(map_id=m), st.one_of(maps, names))),
        st.tuples(st.just("ListFragments"), st.builds(lambda m, s: pb.ListFragmentsRequest(map_id=m, session=s),
                                                       maps, st.sampled_from(["", "r1", "nope"]))),
        st.tuples(st.just("GetFragment"), ids.map(lambda f: pb.GetFragmentRequest(fragment_id=f))),
        st.tuples(st.just("DeleteFragment"), ids.map(lambda f: pb.DeleteFragmentRequest(fragment_id=f))),
        st.tuples(st.just("DeleteSession"), st.builds(lambda m, s: pb.DeleteSessionRequest(map_id=m, session=s),
                                                       maps, st.sampled_from(["", "r1", "r2", "nope"]))),
    )


@st.composite
def raw_bytes(draw, base) -> tuple[str, object]:  # noqa: ANN001
    """A request as malformed bytes: truncated, bit-flipped, random, or invalid UTF-8 in a string."""
    method, request = draw(base)
    blobs = [m.SerializeToString() for m in (request if isinstance(request, list) else [request])] or [b""]
    how = draw(st.sampled_from(["truncate", "flip", "random", "bad_utf8", "append"]))
    out = []
    for blob in blobs:
        if how == "truncate" and blob:
            blob = blob[: draw(st.integers(0, len(blob) - 1))]
        elif how == "flip" and blob:
            i = draw(st.integers(0, len(blob) - 1))
            blob = blob[:i] + bytes([blob[i] ^ draw(st.integers(1, 255))]) + blob[i + 1:]
        elif how == "random":
            blob = draw(st.binary(max_size=200))
        elif how == "bad_utf8":  # field 1 (a string in most requests) holding invalid UTF-8
            bad = draw(st.sampled_from([b"\xff\xfe", b"\xc3\x28", b"\xed\xa0\x80", b"\x80"]))
            blob = bytes([0x0A, len(bad)]) + bad + blob
        else:
            blob = blob + draw(st.binary(min_size=1, max_size=20))
        out.append(blob)
    return method, (out if KIND[method][1] == "client_stream" else out[0])


def cases() -> st.SearchStrategy:
    base = requests()
    return st.one_of(base, base, raw_bytes(base))


# -- the harness ----------------------------------------------------------------------------------
@dataclass
class FuzzTally:
    calls: int = 0
    codes: Counter = field(default_factory=Counter)
    unexpected: list = field(default_factory=list)  # (method, code, details)
    store_changed: list = field(default_factory=list)  # (method, code) of rejected calls that wrote


def call(channel: grpc.Channel, method: str, payload, timeout: float = 20.0,  # noqa: ANN001
         metadata: tuple = ()) -> tuple[grpc.StatusCode, str]:
    """One call; payload = message, list of messages (client stream) or bytes / list of bytes."""
    raw = isinstance(payload, bytes) or (isinstance(payload, list) and payload and isinstance(payload[0], bytes))
    ident = lambda b: b  # noqa: E731 - identity (de)serializer for raw bytes
    ser = ident if raw else (lambda m: m.SerializeToString())
    kind = KIND[method][1]
    try:
        if kind == "unary":
            channel.unary_unary(SERVICE + method, request_serializer=ser, response_deserializer=ident)(
                payload, timeout=timeout, metadata=metadata)
        elif kind == "server_stream":
            for _ in channel.unary_stream(SERVICE + method, request_serializer=ser, response_deserializer=ident)(
                    payload, timeout=timeout, metadata=metadata):
                pass
        else:
            channel.stream_unary(SERVICE + method, request_serializer=ser, response_deserializer=ident)(
                iter(payload), timeout=timeout, metadata=metadata)
    except grpc.RpcError as e:
        return e.code(), e.details() or ""
    return grpc.StatusCode.OK, ""


#: With a one-map token: also PERMISSION_DENIED (another map named). INTERNAL would also be what
#: the reply leak guard answers, so a leak counts as unexpected.
ALLOWED_WITH_TOKEN = ALLOWED | {grpc.StatusCode.PERMISSION_DENIED}


def run_case(channel: grpc.Channel, store, case, tally: FuzzTally, metadata: tuple = (),  # noqa: ANN001
             allowed: frozenset = ALLOWED) -> grpc.StatusCode:
    method, payload = case
    before = store.last_seq()
    code, details = call(channel, method, payload, metadata=metadata)
    tally.calls += 1
    tally.codes[(method, code.name)] += 1
    if code not in allowed:
        tally.unexpected.append((method, code.name, details[:300]))
    if code != grpc.StatusCode.OK and store.last_seq() != before:
        tally.store_changed.append((method, code.name))
    return code
