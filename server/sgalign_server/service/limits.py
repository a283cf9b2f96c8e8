"""Request limits: the configurable bounds, their flags and environment variables, and the
interceptor that checks a request's own numbers before any work.

Where each limit is enforced (every one answers ``RESOURCE_EXHAUSTED`` with the field path first,
bad values ``INVALID_ARGUMENT``; nothing is stored):

* message size: gRPC itself (``--max-message-bytes``, unary) and the stream reassembly
  (``--max-stream-bytes``, the servicer);
* nodes, edges, points, mesh vertices/faces, string lengths, referrals, attributes of a
  fragment: :class:`sgalign_client.fragment.Limits`, checked while decoding it (the servicer);
* ``top_k``, ``max_results``, ``page_size``, the length of scope lists and of the request's own
  strings (a stream's: its header's): :class:`RequestLimitsInterceptor` (here).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, fields, replace
from typing import Iterator, Mapping

import grpc
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from sgalign_client.fragment import DEFAULT_LIMITS, LimitExceeded, Limits
from sgalign_server.service.auth import SERVICE_PREFIX, abort


@dataclass(frozen=True)
class RequestLimits:
    max_top_k: int = 1_000             # MatchNodes.top_k
    max_results: int = 1_000           # ScoreOverlap.max_results
    max_page_size: int = 100_000       # GetUnifiedGraph.page_size
    max_scope_items: int = 10_000      # scope.sessions / scope.fragment_ids entries
    max_string: int = DEFAULT_LIMITS.max_string  # characters of a request's ids and names


DEFAULT_REQUEST_LIMITS = RequestLimits()

#: (flag, env var, Limits or RequestLimits field, help)
LIMIT_FLAGS: tuple[tuple[str, str, str, str], ...] = (
    ("--max-nodes", "SGALIGN_MAX_NODES", "max_nodes", "nodes per fragment"),
    ("--max-edges", "SGALIGN_MAX_EDGES", "max_edges", "edges per fragment"),
    ("--max-points", "SGALIGN_MAX_POINTS", "max_points", "points per node"),
    ("--max-vertices", "SGALIGN_MAX_VERTICES", "max_vertices", "vertices per mesh"),
    ("--max-faces", "SGALIGN_MAX_FACES", "max_faces", "faces per mesh"),
    ("--max-string", "SGALIGN_MAX_STRING", "max_string", "characters per id, label, caption, referral, attribute"),
    ("--max-referrals", "SGALIGN_MAX_REFERRALS", "max_referrals", "referrals per node"),
    ("--max-attributes", "SGALIGN_MAX_ATTRIBUTES", "max_attributes", "attributes per node or fragment"),
    ("--max-top-k", "SGALIGN_MAX_TOP_K", "max_top_k", "MatchNodes top_k"),
    ("--max-results", "SGALIGN_MAX_RESULTS", "max_results", "ScoreOverlap max_results"),
    ("--max-page-size", "SGALIGN_MAX_PAGE_SIZE", "max_page_size", "GetUnifiedGraph page_size"),
    ("--max-scope-items", "SGALIGN_MAX_SCOPE_ITEMS", "max_scope_items", "entries of scope.sessions/fragment_ids"),
)
SIZE_FLAGS = (
    ("--max-message-bytes", "SGALIGN_MAX_MESSAGE_BYTES", "max_message_bytes",
     "unary message limit (default 4 MiB); bigger fragments come by UploadFragmentStream"),
    ("--max-stream-bytes", "SGALIGN_MAX_STREAM_BYTES", "max_stream_bytes",
     "largest serialized fragment an UploadFragmentStream may carry (default 512 MiB)"),
)


def add_limit_arguments(ap: argparse.ArgumentParser, *, skip: tuple[str, ...] = ()) -> None:
    """The limit flags (default None: the environment variable, else the built-in default)."""
    for flag, env, name, what in LIMIT_FLAGS + SIZE_FLAGS:
        if flag not in skip:
            default = getattr(DEFAULT_LIMITS, name, getattr(DEFAULT_REQUEST_LIMITS, name, None))
            ap.add_argument(flag, type=int, default=None, dest=name,
                            help=f"limit: {what} (env {env}" + (f"; default {default})" if default else ")"))


def _positive(args: argparse.Namespace, environ: Mapping[str, str], flag: str, env: str, name: str) -> int | None:
    value = getattr(args, name, None)
    if value is None and environ.get(env, "") != "":
        value = environ[env]
    if value is None:
        return None
    try:
        number = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{flag} ({env}): must be an integer, got {value!r}") from None
    if number < 1:
        raise ValueError(f"{flag} ({env}): must be >= 1, got {number}")
    return number


def limits_from_args(args: argparse.Namespace, environ: Mapping[str, str] = os.environ,
                     ) -> tuple[Limits, RequestLimits, dict[str, int]]:
    """(fragment limits, request limits, {max_message_bytes, max_stream_bytes} given) from flags/env."""
    frag, req, sizes = {}, {}, {}
    frag_names = {f.name for f in fields(Limits)}
    for flag, env, name, _ in LIMIT_FLAGS:
        value = _positive(args, environ, flag, env, name)
        if value is not None:
            (frag if name in frag_names else req)[name] = value
    for flag, env, name, _ in SIZE_FLAGS:
        value = _positive(args, environ, flag, env, name)
        if value is not None:
            sizes[name] = value
    if "max_string" in frag:
        req["max_string"] = frag["max_string"]
    return replace(DEFAULT_LIMITS, **frag), RequestLimits(**req), sizes


class LimitError(Exception):
    def __init__(self, code: grpc.StatusCode, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.code, self.field, self.reason = code, field, reason


def check_request(method: str, request: Message, limits: RequestLimits) -> None:
    """Raise :class:`LimitError` for a request whose own numbers exceed ``limits``."""
    exhausted = grpc.StatusCode.RESOURCE_EXHAUSTED

    def at_most(field: str, value: int, limit: int) -> None:
        if value > limit:
            raise LimitError(exhausted, field, f"{value} exceeds the limit of {limit}")

    if method == "MatchNodes":
        at_most("top_k", request.top_k, limits.max_top_k)
    elif method == "ScoreOverlap":
        at_most("max_results", request.max_results, limits.max_results)
    elif method == "GetUnifiedGraph":
        at_most("page_size", request.page_size, limits.max_page_size)
    _check_strings(request, "", limits, at_most)


def _check_strings(msg: Message, prefix: str, limits: RequestLimits, at_most) -> None:  # noqa: ANN001
    """Lengths of the request's own strings and lists (fragments are checked by their decoder)."""
    for field, value in msg.ListFields():
        path = f"{prefix}{field.name}"
        if field.type == FieldDescriptor.TYPE_STRING:
            if field.is_repeated:
                at_most(path, len(value), limits.max_scope_items)
                for i, v in enumerate(value):
                    at_most(f"{path}[{i}]", len(v), limits.max_string)
            else:
                at_most(path, len(value), limits.max_string)
        elif field.type == FieldDescriptor.TYPE_MESSAGE and not field.is_repeated and \
                field.message_type.name in ("Scope", "FragmentQuery", "UploadHeader"):
            _check_strings(value, f"{path}.", limits, at_most)


def _first_checked(method: str, chunks: Iterator[Message], limits: RequestLimits) -> Iterator[Message]:
    """A client stream's messages, the first checked as the servicer reads it (which maps the error)."""
    for i, chunk in enumerate(chunks):
        if i == 0:
            try:
                check_request(method, chunk, limits)
            except LimitError as e:
                raise LimitExceeded(e.field, e.reason) from None
        yield chunk


class RequestLimitsInterceptor(grpc.ServerInterceptor):
    """Checks unary MapService requests, and a client stream's first message (the upload header),
    against :class:`RequestLimits`."""

    def __init__(self, limits: RequestLimits):
        self.limits = limits

    def intercept_service(self, continuation, handler_call_details):  # noqa: ANN001, ANN201
        handler = continuation(handler_call_details)
        full = handler_call_details.method
        if handler is None or not full.startswith(SERVICE_PREFIX):
            return handler
        method, limits = full[len(SERVICE_PREFIX):], self.limits

        def checked(request, context) -> None:  # noqa: ANN001
            try:
                check_request(method, request, limits)
            except LimitError as e:
                abort(context, method, e.code, str(e))

        kw = dict(request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer)
        if handler.unary_unary is not None:
            inner = handler.unary_unary

            def unary_unary(request, context):  # noqa: ANN001, ANN202
                checked(request, context)
                return inner(request, context)
            return grpc.unary_unary_rpc_method_handler(unary_unary, **kw)
        if handler.unary_stream is not None:
            inner_stream = handler.unary_stream

            def unary_stream(request, context):  # noqa: ANN001, ANN202
                checked(request, context)
                yield from inner_stream(request, context)
            return grpc.unary_stream_rpc_method_handler(unary_stream, **kw)
        if handler.stream_unary is not None:
            inner_upload = handler.stream_unary

            def stream_unary(request_iterator, context):  # noqa: ANN001, ANN202
                return inner_upload(_first_checked(method, request_iterator, limits), context)
            return grpc.stream_unary_rpc_method_handler(stream_unary, **kw)
        return handler


__all__ = ["DEFAULT_REQUEST_LIMITS", "LIMIT_FLAGS", "RequestLimits", "RequestLimitsInterceptor", "add_limit_arguments",
           "check_request", "limits_from_args"]
