"""The typed client of the map server.

>>> with MapClient("localhost:50051") as client:                       # doctest: +SKIP
...     up = client.upload(fragment)                                   # Fragment -> ids + overlaps
...     rows = client.match(fragment, map_id="lab", top_k=5)

Every call has a deadline (``timeout`` seconds, per call overridable). Calls are retried with
exponential backoff on ``UNAVAILABLE`` only, and only when a repeat cannot change the outcome:
reads, and uploads carrying a fragment key (the server deduplicates by key). Deletes and keyless
uploads are never retried. Fragments whose serialized size exceeds the unary limit go by
``UploadFragmentStream`` in chunks.
"""

from __future__ import annotations

import hashlib
import numbers
import random
import time
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence, TypeVar

import grpc

from sgalign.v1 import map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
from sgalign_client.convert import fragment_from_proto, fragment_to_proto
from sgalign_client.fragment import Fragment, Limits

T = TypeVar("T")
DEFAULT_MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # gRPC's default receive limit
#: Replies can be as large as a streamed upload (GetFragment of a big fragment).
DEFAULT_MAX_RECEIVE_BYTES = 513 * 1024 * 1024
_UNARY_MARGIN = 64 * 1024  # room for the request envelope around the fragment
#: Decoding what the server sends back: the server already enforced its own limits.
_READ_LIMITS = Limits(max_nodes=1_000_000, max_edges=10_000_000, max_points=10_000_000, max_vertices=10_000_000,
                      max_faces=20_000_000, max_string=100_000, max_referrals=10_000, max_attributes=10_000)


@dataclass(frozen=True)
class RetryPolicy:
    attempts: int = 4  # calls in all, the first included
    initial_backoff_s: float = 0.1
    max_backoff_s: float = 2.0
    retry_on: tuple[grpc.StatusCode, ...] = (grpc.StatusCode.UNAVAILABLE,)


@dataclass(frozen=True)
class ClientTls:
    """TLS to the server: ``ca`` (PEM file of the CA that signed the server's certificate; empty =
    the system roots); ``cert`` + ``key`` (PEM files) for mutual TLS; ``server_name`` overrides the
    name checked against the server's certificate (default: the target's host)."""

    ca: str = ""
    cert: str = ""
    key: str = ""
    server_name: str = ""

    def credentials(self) -> grpc.ChannelCredentials:
        def read(path: str, what: str) -> bytes | None:
            if not path:
                return None
            try:
                with open(path, "rb") as f:
                    return f.read()
            except OSError as e:
                raise ValueError(f"tls.{what}: cannot read {path!r}: {e.strerror}") from None

        if bool(self.cert) != bool(self.key):
            raise ValueError("tls: mutual TLS needs both cert and key")
        return grpc.ssl_channel_credentials(read(self.ca, "ca"), read(self.key, "key"), read(self.cert, "cert"))


@dataclass(frozen=True)
class UnifiedGraph:
    """The pages of ``GetUnifiedGraph`` joined: every fused node and edge of a map."""

    map_id: str
    nodes: tuple[pb.FusedNode, ...]
    edges: tuple[pb.FusedEdge, ...]
    merged: bool
    poses: tuple[pb.FragmentPose, ...] = ()  # every fragment's pose in the map


def _count(name: str, value: int, default: int) -> int:
    """A request's count field: an integer >= 0 (0 asks for the server's default, ``default``)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
        raise ValueError(f"{name}: must be an integer >= 0 (0 = the server's default, {default}), got {value!r}")
    return int(value)


def _scope(map_id: str = "", sessions: Sequence[str] = (), fragment_ids: Sequence[str | int] = ()) -> pb.Scope:
    return pb.Scope(map_id=map_id, sessions=list(sessions), fragment_ids=[str(f) for f in fragment_ids])


def _query(query: Fragment | str | int) -> pb.FragmentQuery:
    if isinstance(query, Fragment):
        return pb.FragmentQuery(fragment=fragment_to_proto(query))
    return pb.FragmentQuery(fragment_id=str(query))


class MapClient:
    """A connection to one map server.

    Args:
        target: ``host:port``.
        token: API token sent as ``authorization: Bearer <token>`` metadata (when the server checks one).
        timeout: default deadline per call, seconds.
        max_message_bytes: the server's unary limit; bigger fragments are streamed.
        chunk_bytes: size of the streamed chunks (default 1 MiB, at most half the limit).
        retry: the retry policy for idempotent calls.
        channel: an existing channel to use instead of opening one.
        max_receive_bytes: the largest reply accepted (default: the server's largest fragment).
        tls: connect over TLS (or mutual TLS) instead of plaintext.
    """

    def __init__(self, target: str, *, token: str | None = None, timeout: float = 30.0,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, chunk_bytes: int | None = None,
                 retry: RetryPolicy = RetryPolicy(), channel: grpc.Channel | None = None,
                 max_receive_bytes: int = DEFAULT_MAX_RECEIVE_BYTES, tls: ClientTls | None = None):
        if chunk_bytes is None:
            chunk_bytes = min(1024 * 1024, max_message_bytes // 2)
        if chunk_bytes < 1 or chunk_bytes >= max_message_bytes:
            raise ValueError(f"chunk_bytes must be in [1, max_message_bytes), got {chunk_bytes}")
        self.target, self.timeout, self.retry = target, float(timeout), retry
        self.max_message_bytes, self.chunk_bytes = int(max_message_bytes), int(chunk_bytes)
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        options = [
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.max_receive_message_length", max(int(max_receive_bytes), self.max_message_bytes)),
        ]
        if channel is None and tls is not None:
            if tls.server_name:
                options.append(("grpc.ssl_target_name_override", tls.server_name))
            channel = grpc.secure_channel(target, tls.credentials(), options=options)
            self._owns_channel = True
        else:
            self._owns_channel = channel is None
        self._channel = channel or grpc.insecure_channel(target, options=options)
        self._stub = pb_grpc.MapServiceStub(self._channel)

    def close(self) -> None:
        if self._owns_channel:
            self._channel.close()

    def __enter__(self) -> "MapClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plumbing -----------------------------------------------------------------------------
    def _call(self, fn: Callable[..., T], request, *, timeout: float | None, idempotent: bool) -> T:  # noqa: ANN001
        attempts = self.retry.attempts if idempotent else 1
        backoff = self.retry.initial_backoff_s
        for attempt in range(1, attempts + 1):
            try:
                return fn(request, timeout=self.timeout if timeout is None else timeout, metadata=self._metadata)
            except grpc.RpcError as e:
                if attempt == attempts or e.code() not in self.retry.retry_on:
                    raise
            time.sleep(backoff * (0.5 + random.random()))  # jitter
            backoff = min(backoff * 2, self.retry.max_backoff_s)
        raise AssertionError("unreachable")

    # -- upload -------------------------------------------------------------------------------
    def upload(self, fragment: Fragment, *, key: str | None = None, map_id: str | None = None,
               session: str | None = None, timeout: float | None = None) -> pb.UploadFragmentResponse:
        """Store a fragment; ``key``/``map_id``/``session`` override the fragment's own.

        Returns the stored ids (node ids in the fragment's node order), ``created`` (False when an
        earlier upload with the same key and content was returned) and the overlap summary.
        """
        changes = {k: v for k, v in (("key", key), ("map_id", map_id), ("session", session)) if v is not None}
        if changes:
            fragment = fragment.replace(**changes)
        msg = fragment_to_proto(fragment)
        data = msg.SerializeToString(deterministic=True)
        idempotent = bool(fragment.key)
        if len(data) + _UNARY_MARGIN <= self.max_message_bytes:
            return self._call(self._stub.UploadFragment, pb.UploadFragmentRequest(fragment=msg),
                              timeout=timeout, idempotent=idempotent)
        header = pb.UploadHeader(map_id=fragment.map_id, session=fragment.session, key=fragment.key,
                                 total_bytes=len(data), sha256=hashlib.sha256(data).hexdigest())

        def chunks() -> Iterator[pb.UploadFragmentChunk]:
            yield pb.UploadFragmentChunk(header=header)
            for start in range(0, len(data), self.chunk_bytes):
                yield pb.UploadFragmentChunk(data=data[start:start + self.chunk_bytes])

        # a fresh iterator per attempt: a retried stream starts again from the header
        return self._call(lambda _req, **kw: self._stub.UploadFragmentStream(chunks(), **kw), None,
                          timeout=timeout, idempotent=idempotent)

    # -- queries ------------------------------------------------------------------------------
    def match(self, query: Fragment | str | int, *, map_id: str = "", sessions: Sequence[str] = (),
              fragment_ids: Sequence[str | int] = (), top_k: int = 5, min_similarity: float | None = None,
              timeout: float | None = None) -> pb.MatchNodesResponse:
        """Per query node the ``top_k`` most similar stored nodes in the scope (query = a Fragment,
        not stored, or a stored fragment's id)."""
        req = pb.MatchNodesRequest(query=_query(query), scope=_scope(map_id, sessions, fragment_ids),
                                   top_k=_count("top_k", top_k, 5))
        if min_similarity is not None:
            req.min_similarity = min_similarity
        return self._call(self._stub.MatchNodes, req, timeout=timeout, idempotent=True)

    def overlap(self, query: Fragment | str | int, *, map_id: str = "", sessions: Sequence[str] = (),
                fragment_ids: Sequence[str | int] = (), max_results: int = 10,
                timeout: float | None = None) -> pb.ScoreOverlapResponse:
        """The stored fragments in scope scored against the query, best first."""
        req = pb.ScoreOverlapRequest(query=_query(query), scope=_scope(map_id, sessions, fragment_ids),
                                     max_results=_count("max_results", max_results, 10))
        return self._call(self._stub.ScoreOverlap, req, timeout=timeout, idempotent=True)

    def align(self, source_fragment_id: str | int, reference_fragment_id: str | int, *,
              min_similarity: float | None = None, timeout: float | None = None) -> pb.AlignFragmentsResponse:
        req = pb.AlignFragmentsRequest(source_fragment_id=str(source_fragment_id),
                                       reference_fragment_id=str(reference_fragment_id))
        if min_similarity is not None:
            req.min_similarity = min_similarity
        return self._call(self._stub.AlignFragments, req, timeout=timeout, idempotent=True)

    def unified_graph_pages(self, map_id: str, *, page_size: int = 1000, include_points: bool = False,
                            timeout: float | None = None) -> Iterator[pb.UnifiedGraphPage]:
        """The pages as they arrive (not retried midway: a broken stream raises); ``include_points``
        adds each fused node's points (map frame)."""
        req = pb.GetUnifiedGraphRequest(map_id=map_id, page_size=_count("page_size", page_size, 1000),
                                        include_points=include_points)
        yield from self._stub.GetUnifiedGraph(req, timeout=self.timeout if timeout is None else timeout,
                                              metadata=self._metadata)

    def unified_graph(self, map_id: str, *, page_size: int = 1000, include_points: bool = False,
                      timeout: float | None = None) -> UnifiedGraph:
        """All pages joined (the whole stream is retried on UNAVAILABLE)."""
        def fetch(_req, **_kw):  # noqa: ANN001, ANN202
            return list(self.unified_graph_pages(map_id, page_size=page_size, include_points=include_points,
                                                 timeout=timeout))

        pages = self._call(fetch, None, timeout=timeout, idempotent=True)
        return UnifiedGraph(map_id, tuple(n for p in pages for n in p.nodes), tuple(e for p in pages for e in p.edges),
                            all(p.merged for p in pages), tuple(q for p in pages for q in p.poses))

    # -- listing ------------------------------------------------------------------------------
    def list_maps(self, *, timeout: float | None = None) -> list[pb.MapInfo]:
        return list(self._call(self._stub.ListMaps, pb.ListMapsRequest(), timeout=timeout, idempotent=True).maps)

    def list_sessions(self, map_id: str, *, timeout: float | None = None) -> list[pb.SessionInfo]:
        reply = self._call(self._stub.ListSessions, pb.ListSessionsRequest(map_id=map_id), timeout=timeout,
                           idempotent=True)
        return list(reply.sessions)

    def list_fragments(self, map_id: str = "", session: str = "", *,
                       timeout: float | None = None) -> list[pb.FragmentInfo]:
        reply = self._call(self._stub.ListFragments, pb.ListFragmentsRequest(map_id=map_id, session=session),
                           timeout=timeout, idempotent=True)
        return list(reply.fragments)

    def get_fragment(self, fragment_id: str | int, *,
                     timeout: float | None = None) -> tuple[pb.FragmentInfo, Fragment, list[int]]:
        """(what the server knows of it, the fragment itself, its global node ids)."""
        reply = self._call(self._stub.GetFragment, pb.GetFragmentRequest(fragment_id=str(fragment_id)),
                           timeout=timeout, idempotent=True)
        return reply.info, fragment_from_proto(reply.fragment, _READ_LIMITS), list(reply.node_ids)

    # -- deletion (never retried: a repeat after success answers NOT_FOUND) --------------------
    def delete_fragment(self, fragment_id: str | int, *, timeout: float | None = None) -> pb.DeleteFragmentResponse:
        return self._call(self._stub.DeleteFragment, pb.DeleteFragmentRequest(fragment_id=str(fragment_id)),
                          timeout=timeout, idempotent=False)

    def delete_session(self, map_id: str, session: str, *, timeout: float | None = None) -> list[str]:
        reply = self._call(self._stub.DeleteSession, pb.DeleteSessionRequest(map_id=map_id, session=session),
                           timeout=timeout, idempotent=False)
        return list(reply.fragment_ids)
