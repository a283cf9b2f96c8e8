"""The MapService servicer: translates protobuf <-> domain and calls one :class:`Maps` method per RPC.

No SQL, no torch, no matching here; errors become status codes in :mod:`.errors`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Iterator

import grpc
from google.protobuf.message import DecodeError

from sgalign.v1 import fragment_pb2, map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
from sgalign_client.convert import fragment_to_proto
from sgalign_client.fragment import DEFAULT_LIMITS, LimitExceeded, Limits, ValidationError
from sgalign_server.maps import Maps, UploadResult
from sgalign_server.service import translate as tr
from sgalign_server.service.errors import rpc


@dataclass(frozen=True)
class ServiceLimits:
    """Limits checked at the edge, before any work."""

    fragment: Limits = DEFAULT_LIMITS
    max_stream_bytes: int = 512 * 1024 * 1024  # serialized fragment reassembled from a stream


class MapServicer(pb_grpc.MapServiceServicer):
    def __init__(self, maps: Maps, limits: ServiceLimits = ServiceLimits()):
        self.maps = maps
        self.limits = limits

    # -- upload -------------------------------------------------------------------------------
    def _upload_reply(self, result: UploadResult) -> pb.UploadFragmentResponse:
        s = result.fragment
        reply = pb.UploadFragmentResponse(
            fragment=tr.info_to_proto(s), node_ids=[int(i) for i in s.node_ids], node_keys=list(s.node_keys),
            created=result.created, overlaps=[tr.overlap_to_proto(o) for o in result.overlaps],
            overlap_threshold=self.maps.config.overlap_threshold,
        )
        if result.pose is not None:
            tr.pose_to_proto(result.pose, reply.pose)
        return reply

    @rpc
    def UploadFragment(self, request: pb.UploadFragmentRequest, context: grpc.ServicerContext):
        if not request.HasField("fragment"):
            raise ValidationError("fragment", "missing")
        fragment = tr.decode_fragment(request.fragment, self.limits.fragment)
        return self._upload_reply(self.maps.upload(fragment))

    @rpc
    def UploadFragmentStream(self, request_iterator: Iterator[pb.UploadFragmentChunk], context: grpc.ServicerContext):
        header, data = self._reassemble(request_iterator)
        msg = fragment_pb2.Fragment()
        try:
            msg.ParseFromString(data)
        except DecodeError:
            raise ValidationError("data", "the chunks do not form a serialized sgalign.v1.Fragment") from None
        for name in ("map_id", "session", "key"):
            given, inside = getattr(header, name), getattr(msg, name)
            if given and inside and given != inside:
                raise ValidationError(f"header.{name}", f"{given!r} differs from the fragment's {inside!r}")
            if given and not inside:
                setattr(msg, name, given)
        fragment = tr.decode_fragment(msg, self.limits.fragment)
        return self._upload_reply(self.maps.upload(fragment))

    def _reassemble(self, chunks: Iterator[pb.UploadFragmentChunk]) -> tuple[pb.UploadHeader, bytes]:
        """The header and the concatenated data chunks; checks order, total size and hash."""
        header: pb.UploadHeader | None = None
        parts: list[bytes] = []
        received = 0
        for i, chunk in enumerate(chunks):
            which = chunk.WhichOneof("part")
            if header is None:
                if which != "header":
                    raise ValidationError("chunks[0]", "the first message must be the header")
                header = chunk.header
                if header.total_bytes > self.limits.max_stream_bytes:
                    raise LimitExceeded("header.total_bytes", f"{header.total_bytes} bytes exceed the limit of "
                                        f"{self.limits.max_stream_bytes}")
                continue
            if which != "data":
                raise ValidationError(f"chunks[{i}]", "only the first message may be a header")
            received += len(chunk.data)
            if received > header.total_bytes:
                raise ValidationError(f"chunks[{i}]", f"more data than the announced {header.total_bytes} bytes")
            parts.append(chunk.data)
        if header is None:
            raise ValidationError("chunks", "empty stream (no header)")
        if received != header.total_bytes:
            raise ValidationError("header.total_bytes", f"announced {header.total_bytes} bytes, received {received}")
        data = b"".join(parts)
        if header.sha256 and hashlib.sha256(data).hexdigest() != header.sha256.lower():
            raise ValidationError("header.sha256", "does not match the received bytes")
        return header, data

    # -- queries ------------------------------------------------------------------------------
    @rpc
    def MatchNodes(self, request: pb.MatchNodesRequest, context: grpc.ServicerContext):
        query = tr.query_from_proto(request.query, self.limits.fragment)
        rows = self.maps.match_nodes(
            query, tr.scope_from_proto(request.scope), top_k=request.top_k or 5,
            min_similarity=tr.optional_finite(request, "min_similarity"),
        )
        return tr.matches_to_proto(rows, self.maps.model_version)

    @rpc
    def ScoreOverlap(self, request: pb.ScoreOverlapRequest, context: grpc.ServicerContext):
        query = tr.query_from_proto(request.query, self.limits.fragment)
        results = self.maps.score_overlap(query, tr.scope_from_proto(request.scope), request.max_results or 10)
        return pb.ScoreOverlapResponse(results=[tr.overlap_to_proto(o) for o in results],
                                       overlap_threshold=self.maps.config.overlap_threshold)

    @rpc
    def AlignFragments(self, request: pb.AlignFragmentsRequest, context: grpc.ServicerContext):
        alignment = self.maps.align(
            request.source_fragment_id, request.reference_fragment_id,
            tr.optional_finite(request, "min_similarity"),
        )
        return tr.alignment_to_proto(alignment, self.maps.config.overlap_threshold)

    @rpc
    def GetUnifiedGraph(self, request: pb.GetUnifiedGraphRequest, context: grpc.ServicerContext):
        for page in self.maps.unified_graph(request.map_id, request.page_size or 1000, request.include_points):
            yield tr.graph_page_to_proto(page)

    # -- listing and deletion -----------------------------------------------------------------
    @rpc
    def ListMaps(self, request: pb.ListMapsRequest, context: grpc.ServicerContext):
        return pb.ListMapsResponse(maps=[tr.map_info_to_proto(m) for m in self.maps.list_maps()])

    @rpc
    def ListSessions(self, request: pb.ListSessionsRequest, context: grpc.ServicerContext):
        sessions = self.maps.list_sessions(request.map_id)
        return pb.ListSessionsResponse(sessions=[tr.session_info_to_proto(s) for s in sessions])

    @rpc
    def ListFragments(self, request: pb.ListFragmentsRequest, context: grpc.ServicerContext):
        stored = self.maps.list_fragments(request.map_id, request.session)
        return pb.ListFragmentsResponse(fragments=[tr.info_to_proto(s) for s in stored])

    @rpc
    def GetFragment(self, request: pb.GetFragmentRequest, context: grpc.ServicerContext):
        stored, fragment = self.maps.get_fragment(request.fragment_id)
        return pb.GetFragmentResponse(info=tr.info_to_proto(stored), fragment=fragment_to_proto(fragment),
                                      node_ids=[int(i) for i in stored.node_ids])

    @rpc
    def DeleteFragment(self, request: pb.DeleteFragmentRequest, context: grpc.ServicerContext):
        if not request.fragment_id:
            raise ValidationError("fragment_id", "must not be empty")
        seq = self.maps.delete_fragment(request.fragment_id)
        return pb.DeleteFragmentResponse(fragment_id=request.fragment_id, seq=int(seq))

    @rpc
    def DeleteSession(self, request: pb.DeleteSessionRequest, context: grpc.ServicerContext):
        ids = self.maps.delete_session(request.map_id, request.session)
        return pb.DeleteSessionResponse(fragment_ids=[str(i) for i in ids])


__all__ = ["MapServicer", "ServiceLimits"]
