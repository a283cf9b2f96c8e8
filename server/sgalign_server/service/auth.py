"""Authentication at the gRPC edge: bearer tokens, roles per RPC, the loopback rule.

Every ``sgalign.v1.MapService`` call passes :class:`AuthInterceptor` before the servicer
(health and reflection stay open):

1. **Auth off** (no active token and ``--auth auto``, or ``--auth off``): only loopback peers
   are served, unless the server was started with ``--insecure``; others get ``PERMISSION_DENIED``.
2. **Auth on**: the call needs ``authorization: Bearer <token>`` metadata naming an active token
   (else ``UNAUTHENTICATED``), whose role is at least the RPC's (:data:`REQUIRED_ROLE`, else
   ``PERMISSION_DENIED``), on the map(s) the request touches (:mod:`.access`, else
   ``PERMISSION_DENIED``); "every map" scopes are narrowed to the token's map and replies are
   checked to hold nothing of another map.

Verified tokens and the "is auth on" answer are cached for ``cache_s`` seconds (default 2): a
revoked token stops working within that time, and so does a server whose first token was just
created start requiring tokens.
"""

from __future__ import annotations

import enum
import hashlib
import ipaddress
import json
import logging
import threading
import time
import uuid
from typing import Callable, Iterator

import grpc

from sgalign_client.fragment import LimitExceeded, ValidationError
from sgalign_server.service.access import AccessDenied, AccessPolicy, LeakDetected
from sgalign_server.store.tokens import Role, TokenInfo, TokenRepository

log = logging.getLogger("sgalign_server.auth")
SERVICE_PREFIX = "/sgalign.v1.MapService/"
REQUEST_ID_KEY = "x-request-id"

#: The least role each RPC needs: readers read, writers add, admins delete. An RPC missing here
#: (and from access.py's rules) is refused to every token but an admin of every map ("*").
REQUIRED_ROLE: dict[str, Role] = {
    "UploadFragment": Role.writer,
    "UploadFragmentStream": Role.writer,
    "MatchNodes": Role.reader,
    "ScoreOverlap": Role.reader,
    "AlignFragments": Role.reader,
    "GetUnifiedGraph": Role.reader,
    "ListMaps": Role.reader,
    "ListSessions": Role.reader,
    "ListFragments": Role.reader,
    "GetFragment": Role.reader,
    "DeleteFragment": Role.admin,
    "DeleteSession": Role.admin,
}


class AuthMode(str, enum.Enum):
    auto = "auto"          # on exactly when at least one active token exists
    required = "required"  # always on (no token yet = nobody gets in)
    off = "off"            # never on (loopback only unless --insecure)


def is_loopback_host(host: str) -> bool:
    """Whether a listen address only accepts local connections (``0.0.0.0``/``[::]`` do not)."""
    h = host.strip().strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def is_loopback_peer(peer: str) -> bool:
    """Whether a gRPC peer string (``ipv4:127.0.0.1:5``, ``ipv6:[::1]:5``, ``unix:...``) is local."""
    if peer.startswith("unix:") or peer.startswith("unix-abstract:"):
        return True
    kind, _, rest = peer.partition(":")
    if kind == "ipv4":
        host = rest.rsplit(":", 1)[0]
    elif kind == "ipv6":
        host = rest.rsplit(":", 1)[0].strip("[]")
    else:
        return False
    host = host.split("%", 1)[0]
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(addr, "ipv4_mapped", None)
    return addr.is_loopback or bool(mapped and mapped.is_loopback)


def check_bind(host: str, auth_on_at_start: bool, insecure: bool) -> None:
    """Refuse to listen beyond loopback without authentication unless ``--insecure``."""
    if is_loopback_host(host) or auth_on_at_start:
        return
    if not insecure:
        raise ValueError(
            f"--host: {host!r} is not a loopback address and no API token exists (or --auth off): create one "
            "with `sgalign-server token create`, or pass --auth required, or --insecure to serve without "
            "authentication")
    log.warning("serving on %s WITHOUT authentication (--insecure): anyone who can reach it may read and "
                "change every map", host)


def bearer_token(metadata) -> str | None:  # noqa: ANN001 - gRPC invocation metadata
    for key, value in metadata or ():
        if key == "authorization" and isinstance(value, str):
            scheme, _, token = value.partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
            return ""
    return None


class Authenticator:
    """Token verification with a short cache (keyed by the token's sha256, never the token)."""

    def __init__(self, tokens: TokenRepository, mode: AuthMode = AuthMode.auto, cache_s: float = 2.0):
        self.tokens, self.mode, self.cache_s = tokens, AuthMode(mode), float(cache_s)
        self._lock = threading.Lock()
        self._verified: dict[str, tuple[float, TokenInfo | None]] = {}
        self._enabled: tuple[float, bool] | None = None

    def enabled(self) -> bool:
        if self.mode is not AuthMode.auto:
            return self.mode is AuthMode.required
        now = time.monotonic()
        with self._lock:
            if self._enabled is not None and now - self._enabled[0] < self.cache_s:
                return self._enabled[1]
        value = self.tokens.any_active()
        with self._lock:
            self._enabled = (now, value)
        return value

    def verify(self, text: str) -> TokenInfo | None:
        digest = hashlib.sha256(text.encode("utf-8", "replace")).hexdigest()
        now = time.monotonic()
        with self._lock:
            hit = self._verified.get(digest)
            if hit is not None and now - hit[0] < self.cache_s:
                return hit[1]
        info = self.tokens.verify(text)
        with self._lock:
            if len(self._verified) > 10_000:
                self._verified.clear()
            self._verified[digest] = (now, info)
        return info


class _Abort(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def abort(context: grpc.ServicerContext, method: str, code: grpc.StatusCode, message: str) -> None:
    """End a call at the edge with ``code``: request id in the trailers, one JSON log line."""
    rid = uuid.uuid4().hex[:16]
    context.set_trailing_metadata(((REQUEST_ID_KEY, rid),))
    log.info(json.dumps({"method": method, "status": code.name, "request_id": rid, "peer": context.peer(),
                         "reason": message}))
    context.abort(code, message)


class AuthInterceptor(grpc.ServerInterceptor):
    """See the module docstring. ``insecure`` lets non-loopback peers in while auth is off."""

    def __init__(self, authenticator: Authenticator, policy: AccessPolicy, insecure: bool = False):
        self.authenticator, self.policy, self.insecure = authenticator, policy, insecure

    def _principal(self, method: str, context: grpc.ServicerContext) -> TokenInfo | None:
        """The caller's token (None: auth is off and the caller may do everything)."""
        if not self.authenticator.enabled():
            if self.insecure or is_loopback_peer(context.peer()):
                return None
            raise _Abort(grpc.StatusCode.PERMISSION_DENIED, "this server has no API tokens and serves only "
                         "loopback connections")
        text = bearer_token(context.invocation_metadata())
        if text is None:
            raise _Abort(grpc.StatusCode.UNAUTHENTICATED, "missing `authorization: Bearer <token>` metadata")
        info = self.authenticator.verify(text) if text else None
        if info is None:
            raise _Abort(grpc.StatusCode.UNAUTHENTICATED, "invalid or revoked API token")
        needed = REQUIRED_ROLE.get(method, Role.admin)  # an RPC without a rule: admins of "*" only (access.py)
        if info.role < needed:
            raise _Abort(grpc.StatusCode.PERMISSION_DENIED, f"{method} needs the {needed.name} role; token "
                         f"{info.token_id} is {info.role.name} of map {info.map_id!r}")
        return info

    def _guard(self, method: str, context: grpc.ServicerContext, fn: Callable[[], object]):
        try:
            return fn()
        except _Abort as e:
            abort(context, method, e.code, e.message)
        except AccessDenied as e:
            abort(context, method, grpc.StatusCode.PERMISSION_DENIED, str(e))
        except ValidationError as e:  # a stream's first chunk did not parse (read to check its header)
            code = grpc.StatusCode.RESOURCE_EXHAUSTED if isinstance(e, LimitExceeded) else grpc.StatusCode.INVALID_ARGUMENT
            abort(context, method, code, str(e))
        except LeakDetected as e:
            log.error("blocked a reply of %s: %s", method, e)
            abort(context, method, grpc.StatusCode.INTERNAL, "internal error (a reply failed the tenancy check)")

    def intercept_service(self, continuation, handler_call_details):  # noqa: ANN001, ANN201
        handler = continuation(handler_call_details)
        full = handler_call_details.method
        if handler is None or not full.startswith(SERVICE_PREFIX):
            return handler  # health, reflection: open
        method = full[len(SERVICE_PREFIX):]
        policy, guard = self.policy, self._guard

        if handler.unary_unary is not None:
            inner = handler.unary_unary

            def unary_unary(request, context):  # noqa: ANN001, ANN202
                who = guard(method, context, lambda: self._principal(method, context))
                request = guard(method, context, lambda: policy.authorize(method, request, who))
                reply = inner(request, context)
                return guard(method, context, lambda: policy.filter_reply(method, reply, who))

            return grpc.unary_unary_rpc_method_handler(unary_unary, handler.request_deserializer,
                                                       handler.response_serializer)
        if handler.unary_stream is not None:
            inner_stream = handler.unary_stream

            def unary_stream(request, context) -> Iterator:  # noqa: ANN001
                who = guard(method, context, lambda: self._principal(method, context))
                request = guard(method, context, lambda: policy.authorize(method, request, who))
                for reply in inner_stream(request, context):
                    yield guard(method, context, lambda r=reply: policy.filter_reply(method, r, who))

            return grpc.unary_stream_rpc_method_handler(unary_stream, handler.request_deserializer,
                                                        handler.response_serializer)
        if handler.stream_unary is not None:
            inner_client_stream = handler.stream_unary

            def stream_unary(request_iterator, context):  # noqa: ANN001, ANN202
                who = guard(method, context, lambda: self._principal(method, context))
                requests = guard(method, context, lambda: policy.authorize_stream(method, request_iterator, who))
                reply = inner_client_stream(requests, context)
                return guard(method, context, lambda: policy.filter_reply(method, reply, who))

            return grpc.stream_unary_rpc_method_handler(stream_unary, handler.request_deserializer,
                                                        handler.response_serializer)
        return handler


__all__ = ["AuthInterceptor", "AuthMode", "Authenticator", "REQUIRED_ROLE", "abort", "bearer_token", "check_bind",
           "is_loopback_host", "is_loopback_peer"]
