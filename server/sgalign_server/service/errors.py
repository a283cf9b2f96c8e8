"""Domain errors -> gRPC status codes, and one structured log line per request.

Every servicer method is wrapped by :func:`rpc`: it gives the call a request id (sent back in the
trailing metadata ``x-request-id``), turns the domain's errors into status codes with their
message (field path first for bad input), turns anything unexpected into ``INTERNAL`` with the
request id only (the traceback goes to the server log, never to the client), and logs one JSON
line per call: method, status, duration, request id. A call the client cancelled or let time out
(its request stream raises ``grpc.RpcError``) is logged as ``CANCELLED``/``DEADLINE_EXCEEDED``.
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import time
import uuid
from typing import Callable

import grpc

from sgalign_client.fragment import LimitExceeded, ValidationError
from sgalign_server.store.errors import DuplicateKey, NotFound

log = logging.getLogger("sgalign_server.requests")
REQUEST_ID_KEY = "x-request-id"


def status_of(exc: BaseException) -> tuple[grpc.StatusCode, str] | None:
    """The status code and message for a domain error, or None for an unexpected one."""
    from sgalign_server.maps import KeyConflict  # maps imports the store; keep this module light

    if isinstance(exc, LimitExceeded):
        return grpc.StatusCode.RESOURCE_EXHAUSTED, str(exc)
    if isinstance(exc, ValidationError):
        return grpc.StatusCode.INVALID_ARGUMENT, str(exc)
    if isinstance(exc, NotFound):
        return grpc.StatusCode.NOT_FOUND, str(exc)
    if isinstance(exc, (KeyConflict, DuplicateKey)):
        return grpc.StatusCode.ALREADY_EXISTS, str(exc)
    return None


def _caller_request_id(context: grpc.ServicerContext) -> str:
    for key, value in context.invocation_metadata() or ():
        if key == REQUEST_ID_KEY and isinstance(value, str) and 0 < len(value) <= 64 and value.isprintable():
            return value
    return uuid.uuid4().hex[:16]


class _Call:
    """Book-keeping of one call: request id, start time, the final log line."""

    def __init__(self, method: str, context: grpc.ServicerContext):
        self.method, self.context = method, context
        self.request_id = _caller_request_id(context)
        self.start = time.perf_counter()
        context.set_trailing_metadata(((REQUEST_ID_KEY, self.request_id),))

    def fail(self, exc: BaseException):
        """Abort the call with the status of ``exc`` (always raises)."""
        if isinstance(exc, grpc.RpcError) or not self.context.is_active():
            code = self._ended_code(exc)
            self.done(code)
            self.context.abort(code, f"call ended by the client ({code.name})")
        known = status_of(exc)
        if known is None:
            log.exception("request %s (%s) failed", self.request_id, self.method)
            code, message = grpc.StatusCode.INTERNAL, f"internal error (request id {self.request_id})"
        else:
            code, message = known
        self.done(code)
        self.context.abort(code, message)

    def _ended_code(self, exc: BaseException) -> grpc.StatusCode:
        """The RpcError's own code, else DEADLINE_EXCEEDED past the deadline, else CANCELLED."""
        code = exc.code() if isinstance(exc, grpc.RpcError) and callable(getattr(exc, "code", None)) else None
        if isinstance(code, grpc.StatusCode):
            return code
        return grpc.StatusCode.DEADLINE_EXCEEDED if self.context.time_remaining() <= 0 else grpc.StatusCode.CANCELLED

    def done(self, code: grpc.StatusCode) -> None:
        log.info(json.dumps({
            "method": self.method, "status": code.name, "request_id": self.request_id,
            "duration_ms": round((time.perf_counter() - self.start) * 1000, 3),
            "peer": self.context.peer(),
        }))


def rpc(fn: Callable) -> Callable:
    """Wrap a servicer method (unary or server-streaming) with error mapping and request logging."""
    method = fn.__name__

    if inspect.isgeneratorfunction(fn):
        @functools.wraps(fn)
        def stream(self, request, context):
            call = _Call(method, context)
            try:
                yield from fn(self, request, context)
            except Exception as exc:  # noqa: BLE001 - the edge: every error becomes a status
                call.fail(exc)
            else:
                call.done(grpc.StatusCode.OK)
        return stream

    @functools.wraps(fn)
    def unary(self, request, context):
        call = _Call(method, context)
        try:
            reply = fn(self, request, context)
        except Exception as exc:  # noqa: BLE001 - the edge: every error becomes a status
            call.fail(exc)
        call.done(grpc.StatusCode.OK)
        return reply
    return unary
