"""Which map each request touches, and the tenancy rules on requests and replies.

A token grants one role on one map (or on every map, ``"*"``). For a one-map token:

* A request that names a map (``map_id``, ``scope.map_id``, an upload's fragment or stream
  header) must name the token's map; one that names stored fragments (``fragment_id``,
  ``query.fragment_id``, ``scope.fragment_ids``, the two of ``AlignFragments``) must name
  fragments of the token's map. Otherwise :class:`AccessDenied` (``PERMISSION_DENIED``).
  Unknown or malformed ids pass through, so the servicer answers them as without auth.
* "Everything the caller may read" (an empty ``scope.map_id``, ``ListFragments`` without a map,
  a stream header without a map) is rewritten to the token's map before the servicer runs, so
  searches never even visit another map; ``ListMaps`` is filtered to the token's map.
* Every reply is then walked: a ``map_id`` field naming another map anywhere in it is a bug that
  must not reach the client (:class:`LeakDetected`, answered ``INTERNAL`` and logged).
"""

from __future__ import annotations

import itertools
from typing import Callable, Iterable, Iterator

from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from sgalign.v1 import map_service_pb2 as pb
from sgalign_server.store.tokens import ALL_MAPS, Role, TokenInfo


class AccessDenied(Exception):
    """The token does not cover a map or fragment the request names (PERMISSION_DENIED)."""


class LeakDetected(Exception):
    """A reply holds data of a map the caller may not read (never sent)."""


def _fragment_int(value: str) -> int | None:
    text = str(value).strip()
    return int(text) if text.isascii() and text.isdigit() and len(text) <= 18 else None


class AccessPolicy:
    """The tenancy rules. ``fragment_maps`` maps stored fragment ids to their map names (ids
    not in the store absent): :func:`sgalign_server.store.ownership.fragment_maps` bound to the
    store's engine."""

    def __init__(self, fragment_maps: Callable[[Iterable[int]], dict[int, str]]):
        self.fragment_maps = fragment_maps

    # -- requests ----------------------------------------------------------------------------
    @staticmethod
    def _unrestricted(who: TokenInfo | None) -> bool:
        return who is None or who.map_id == ALL_MAPS

    @staticmethod
    def _check_map(who: TokenInfo, map_id: str, field: str) -> None:
        if map_id and map_id != who.map_id:
            raise AccessDenied(f"{field}: token {who.token_id} does not grant map {map_id[:200]!r}")

    def _check_fragments(self, who: TokenInfo, named: list[tuple[str, str]]) -> None:
        """``named``: (request field, wire fragment id) pairs."""
        ids = {f: _fragment_int(v) for f, v in named}
        owners = self.fragment_maps(i for i in ids.values() if i is not None)
        for field, fid in ids.items():
            owner = owners.get(fid) if fid is not None else None
            if owner is not None and owner != who.map_id:
                raise AccessDenied(f"{field}: fragment {fid} is not in a map token {who.token_id} grants")

    def _scoped(self, who: TokenInfo, query: pb.FragmentQuery, scope: pb.Scope) -> None:
        self._check_map(who, scope.map_id, "scope.map_id")
        named = [(f"scope.fragment_ids[{i}]", f) for i, f in enumerate(scope.fragment_ids)]
        if query.WhichOneof("query") == "fragment_id":
            named.append(("query.fragment_id", query.fragment_id))
        self._check_fragments(who, named)
        if not scope.map_id:
            scope.map_id = who.map_id

    def authorize(self, method: str, request: Message, who: TokenInfo | None) -> Message:
        """The request to run (maybe narrowed to the token's map), or AccessDenied."""
        if self._unrestricted(who):
            return request
        if method == "UploadFragment":
            self._check_map(who, request.fragment.map_id, "fragment.map_id")
        elif method in ("MatchNodes", "ScoreOverlap"):
            request = _copy(request)
            self._scoped(who, request.query, request.scope)
        elif method == "AlignFragments":
            self._check_fragments(who, [("source_fragment_id", request.source_fragment_id),
                                        ("reference_fragment_id", request.reference_fragment_id)])
        elif method in ("GetUnifiedGraph", "ListSessions", "DeleteSession"):
            self._check_map(who, request.map_id, "map_id")
        elif method == "ListFragments":
            self._check_map(who, request.map_id, "map_id")
            if not request.map_id:
                request = _copy(request)
                request.map_id = who.map_id
        elif method in ("GetFragment", "DeleteFragment"):
            self._check_fragments(who, [("fragment_id", request.fragment_id)])
        elif method != "ListMaps":
            raise AccessDenied(f"{method}: no access rule")  # fail closed for RPCs added later
        return request

    def authorize_stream(self, method: str, chunks: Iterator[pb.UploadFragmentChunk],
                         who: TokenInfo | None) -> Iterator[pb.UploadFragmentChunk]:
        """UploadFragmentStream: check (or fill) the header's map; the chunks to pass on."""
        if self._unrestricted(who):
            return chunks
        first = next(chunks, None)
        if first is None:
            return iter(())
        if first.WhichOneof("part") == "header":
            self._check_map(who, first.header.map_id, "header.map_id")
            if not first.header.map_id:
                first = _copy(first)
                first.header.map_id = who.map_id  # the servicer rejects a fragment of another map
        return itertools.chain([first], chunks)

    # -- replies -----------------------------------------------------------------------------
    def filter_reply(self, method: str, reply: Message, who: TokenInfo | None) -> Message:
        if self._unrestricted(who):
            return reply
        if method == "ListMaps":
            reply = pb.ListMapsResponse(maps=[m for m in reply.maps if m.map_id == who.map_id])
        foreign = _foreign_map(reply, who.map_id)
        if foreign is not None:
            raise LeakDetected(f"{type(reply).__name__} names map {foreign[:200]!r}; token {who.token_id} grants "
                               f"{who.map_id!r}")
        return reply


def _copy(msg: Message) -> Message:
    out = type(msg)()
    out.CopyFrom(msg)
    return out


def _foreign_map(msg: Message, allowed: str) -> str | None:
    """The first non-empty ``map_id`` field (at any depth) other than ``allowed``, or None."""
    for field, value in msg.ListFields():
        if field.type != FieldDescriptor.TYPE_MESSAGE:
            if field.name == "map_id" and value and value != allowed:
                return value
            continue
        if field.message_type.GetOptions().map_entry:
            continue
        for sub in (value if field.is_repeated else (value,)):
            found = _foreign_map(sub, allowed)
            if found is not None:
                return found
    return None


__all__ = ["AccessDenied", "AccessPolicy", "LeakDetected", "Role"]
