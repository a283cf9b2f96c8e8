"""Malformed request bytes answer ``INVALID_ARGUMENT``, not gRPC's default ``INTERNAL``.

gRPC deserializes a request before any handler code runs and answers a parse failure (truncated
varints, invalid UTF-8 in a string field, wrong wire types) with ``INTERNAL: Exception
deserializing request!``. :class:`DecodingInterceptor` takes the raw bytes instead and parses them
itself, so such a request is named as the client's fault. For a client stream a bad chunk raises
:class:`ValidationError` inside the servicer's iteration (the servicer maps it to the same code).
"""

from __future__ import annotations

from typing import Callable, Iterator

import grpc
from google.protobuf.message import DecodeError

from sgalign_client.fragment import ValidationError
from sgalign_server.service.auth import SERVICE_PREFIX, abort


def _decoder(deserialize: Callable[[bytes], object]) -> Callable[[bytes], object]:
    def decode(data: bytes) -> object:
        try:
            return deserialize(data)
        except (DecodeError, UnicodeDecodeError, ValueError, RuntimeError) as e:
            raise ValidationError("request", f"not a valid protobuf message of this RPC ({type(e).__name__})") from None
    return decode


class DecodingInterceptor(grpc.ServerInterceptor):
    """Install it right after the metrics interceptor (before auth: those read parsed requests)."""

    def intercept_service(self, continuation, handler_call_details):  # noqa: ANN001, ANN201
        handler = continuation(handler_call_details)
        full = handler_call_details.method
        if handler is None or not full.startswith(SERVICE_PREFIX) or handler.request_deserializer is None:
            return handler
        method, decode = full[len(SERVICE_PREFIX):], _decoder(handler.request_deserializer)
        out = dict(request_deserializer=None, response_serializer=handler.response_serializer)

        def parsed(data: bytes, context: grpc.ServicerContext):  # noqa: ANN202
            try:
                return decode(data)
            except ValidationError as e:
                abort(context, method, grpc.StatusCode.INVALID_ARGUMENT, str(e))

        if handler.unary_unary is not None:
            inner = handler.unary_unary
            return grpc.unary_unary_rpc_method_handler(lambda data, ctx: inner(parsed(data, ctx), ctx), **out)
        if handler.unary_stream is not None:
            inner_stream = handler.unary_stream

            def unary_stream(data: bytes, context: grpc.ServicerContext) -> Iterator:
                yield from inner_stream(parsed(data, context), context)
            return grpc.unary_stream_rpc_method_handler(unary_stream, **out)
        if handler.stream_unary is not None:
            inner_client = handler.stream_unary
            return grpc.stream_unary_rpc_method_handler(lambda chunks, ctx: inner_client(map(decode, chunks), ctx), **out)
        return handler


__all__ = ["DecodingInterceptor"]
