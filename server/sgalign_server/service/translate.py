"""Protobuf <-> the use cases' domain values (sgalign_server.maps), one function per message."""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from sgalign.v1 import fragment_pb2, map_service_pb2 as pb
from sgalign_client.convert import fragment_from_proto
from sgalign_client.fragment import Box, Fragment, Limits, ValidationError
from sgalign_server.maps import Alignment, GraphPage, OverlapScore, Query, QueryNodeMatches, Scope
from sgalign_server.matching.registration import Registration


def scope_from_proto(msg: pb.Scope) -> Scope:
    for i, s in enumerate(msg.sessions):
        if not s:
            raise ValidationError(f"scope.sessions[{i}]", "must not be empty")
    for i, f in enumerate(msg.fragment_ids):
        if not f:
            raise ValidationError(f"scope.fragment_ids[{i}]", "must not be empty")
    return Scope(map_id=msg.map_id, sessions=tuple(msg.sessions), fragment_ids=tuple(msg.fragment_ids))


def _check_boxes(msg: fragment_pb2.Fragment) -> None:
    """Name the node of a non-finite box. (convert.node_from_proto builds the Box outside the
    block that adds the node's path, so its error would say only ``box.center``.)"""
    for i, node in enumerate(msg.nodes):
        if node.HasField("box"):
            path = f'nodes["{node.id}"]' if node.id else f"nodes[{i}]"
            for name in ("center", "size"):
                if not all(math.isfinite(v) for v in getattr(node.box, name)):
                    raise ValidationError(f"{path}.box.{name}", "contains NaN or Inf")
            if not math.isfinite(node.box.yaw):
                raise ValidationError(f"{path}.box.yaw", "must be finite")


def decode_fragment(msg: fragment_pb2.Fragment, limits: Limits) -> Fragment:
    """Decode and validate an uploaded or inline fragment; errors name the field."""
    _check_boxes(msg)
    return fragment_from_proto(msg, limits)


def query_from_proto(msg: pb.FragmentQuery, limits: Limits) -> Query:
    which = msg.WhichOneof("query")
    if which == "fragment_id":
        if not msg.fragment_id:
            raise ValidationError("query.fragment_id", "must not be empty")
        return msg.fragment_id
    if which == "fragment":
        try:
            fragment = decode_fragment(msg.fragment, limits)
            if not fragment.nodes:
                raise ValidationError("nodes", "a fragment needs at least one node")  # as an upload says
            return fragment
        except ValidationError as e:
            raise type(e)(f"query.fragment.{e.field}", e.reason) from None
    raise ValidationError("query", "set fragment_id or fragment")


def optional_finite(msg, name: str) -> float | None:  # noqa: ANN001 - a request message
    """An ``optional double`` field: None when unset; NaN or Inf is invalid."""
    if not msg.HasField(name):
        return None
    value = getattr(msg, name)
    if not math.isfinite(value):
        raise ValidationError(name, "must be finite")
    return value


def info_to_proto(stored) -> pb.FragmentInfo:  # noqa: ANN001 - a store.StoredFragment
    return pb.FragmentInfo(
        fragment_id=str(stored.fragment_id), map_id=stored.map_id, session=stored.session, key=stored.key or "",
        content_hash=stored.content_hash, num_nodes=len(stored.node_ids), num_edges=int(stored.num_edges),
        seq=int(stored.seq), created_at=_seconds(stored.created_at), model_version=stored.model_version or "",
    )


def _seconds(value) -> float:  # noqa: ANN001 - datetime or float
    return float(value.timestamp()) if hasattr(value, "timestamp") else float(value or 0.0)


def registration_to_proto(reg: Registration | None, out: pb.Registration) -> None:
    if reg is None:
        return
    out.transform.matrix.extend(float(v) for v in np.asarray(reg.T, dtype=np.float64).reshape(16))
    out.inliers = len(reg.inliers)
    out.rmse = float(reg.rmse)
    out.confidence = float(reg.confidence)


def overlap_to_proto(o: OverlapScore) -> pb.OverlapResult:
    msg = pb.OverlapResult(
        fragment_id=str(o.fragment.fragment_id), map_id=o.fragment.map_id, session=o.fragment.session,
        alignment_score=o.alignment_score, mutual_matches=o.mutual_matches, overlaps=o.overlaps,
    )
    registration_to_proto(o.registration, msg.registration)
    return msg


def matches_to_proto(rows: Iterable[QueryNodeMatches], model_version: str) -> pb.MatchNodesResponse:
    return pb.MatchNodesResponse(
        model_version=model_version,
        nodes=[pb.QueryNodeMatches(node_key=r.node_key, matches=[
            pb.NodeMatch(node_id=m.node_id, node_key=m.node_key, fragment_id=m.fragment_id, map_id=m.map_id,
                         session=m.session, similarity=m.similarity, rank=m.rank)
            for m in r.matches]) for r in rows],
    )


def alignment_to_proto(a: Alignment, threshold: float) -> pb.AlignFragmentsResponse:
    s, r = a.source, a.reference
    msg = pb.AlignFragmentsResponse(
        alignment_score=a.alignment_score, overlaps=a.overlaps, overlap_threshold=threshold,
        matches=[pb.NodeCorrespondence(
            source_node_id=int(s.node_ids[m.source_index]), source_node_key=s.node_keys[m.source_index],
            reference_node_id=int(r.node_ids[m.reference_index]), reference_node_key=r.node_keys[m.reference_index],
            similarity=m.similarity) for m in a.matches],
    )
    registration_to_proto(a.registration, msg.registration)
    return msg


def _box_to_proto(box: Box, out: fragment_pb2.Box) -> None:
    out.center.extend(float(v) for v in box.center)
    out.size.extend(float(v) for v in box.size)
    out.yaw = float(box.yaw)


def pose_to_proto(pose, out: pb.FragmentPose) -> None:  # noqa: ANN001 - a map_values.FragmentPose
    out.fragment_id, out.session = pose.fragment_id, pose.session
    out.transform.matrix.extend(float(v) for v in np.asarray(pose.transform, dtype=np.float64).reshape(16))
    out.component, out.in_map_frame = int(pose.component), bool(pose.in_map_frame)


def graph_page_to_proto(page: GraphPage) -> pb.UnifiedGraphPage:
    msg = pb.UnifiedGraphPage(map_id=page.map_id, page=page.page, last=page.last, total_nodes=page.total_nodes,
                              merged=page.merged)
    for p in page.poses:
        pose_to_proto(p, msg.poses.add())
    for n in page.nodes:
        node = msg.nodes.add(cluster_id=n.cluster_id, component=n.component, members=[
            pb.NodeProvenance(node_id=m.node_id, node_key=m.node_key, fragment_id=m.fragment_id, session=m.session,
                              similarity=m.similarity) for m in n.members])
        if n.label is not None:
            node.label = n.label
        if n.caption is not None:
            node.caption = n.caption
        if n.box is not None:
            _box_to_proto(n.box, node.box)
        if n.points is not None and len(n.points):
            node.points.num_points = len(n.points)
            node.points.xyz = np.ascontiguousarray(n.points, dtype="<f4").tobytes()
            if n.colors is not None:
                node.points.rgb = np.ascontiguousarray(n.colors, dtype=np.uint8).tobytes()
    msg.edges.extend(pb.FusedEdge(source=e.source, target=e.target, relations=list(e.relations)) for e in page.edges)
    return msg


def map_info_to_proto(m) -> pb.MapInfo:  # noqa: ANN001 - a store.MapInfo
    return pb.MapInfo(map_id=m.map_id, num_sessions=int(m.num_sessions), num_fragments=int(m.num_fragments),
                      num_nodes=int(m.num_nodes))


def session_info_to_proto(s) -> pb.SessionInfo:  # noqa: ANN001 - a store.SessionInfo
    return pb.SessionInfo(session=s.session, num_fragments=int(s.num_fragments), num_nodes=int(s.num_nodes))
