"""Prometheus metrics of one server, on their own registry, served over HTTP on ``--metrics-port``.

* ``sgalign_rpc_requests_total{method,code}``: finished calls by method and status code
* ``sgalign_rpc_errors_total{method,code}``: the same, for codes other than OK
* ``sgalign_rpc_latency_seconds{method}``: a histogram of call durations (streaming calls: until
  the last reply)
* ``sgalign_rpc_in_flight{method}``
* ``sgalign_index_vectors``: vectors in the FAISS index (read at scrape time)
* ``sgalign_encode_seconds``: a histogram of encoder calls (one per uploaded or inline fragment)
* ``sgalign_merge_seconds``: a histogram of map merges, one per new upload (the merge of the
  fragment into its map's state, from when it is handed to the merger until its result is back;
  observed by ``Maps.upload``)
* ``sgalign_pair_registrations_total{source}``: stored fragment pairs an overlap question
  (ScoreOverlap, AlignFragments, an upload's summary) answered, by where their registration came
  from: ``merge`` (the upload's own merge), ``kept`` (registered before, ``Maps._pairs``),
  ``posed`` (the map's poses checked, not registered: ``MergeConfig.max_links``) or
  ``registered`` (made for this question)

A registry per server (not the process-wide default) so tests may run several servers.
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import grpc
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

log = logging.getLogger(__name__)
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class ServerMetrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self.requests = Counter("sgalign_rpc_requests", "Finished RPCs", ("method", "code"), registry=r)
        self.errors = Counter("sgalign_rpc_errors", "Finished RPCs with a status other than OK", ("method", "code"),
                              registry=r)
        self.latency = Histogram("sgalign_rpc_latency_seconds", "RPC duration", ("method",), registry=r,
                                 buckets=LATENCY_BUCKETS)
        self.in_flight = Gauge("sgalign_rpc_in_flight", "RPCs being served", ("method",), registry=r)
        self.index_vectors = Gauge("sgalign_index_vectors", "Vectors in the vector index", registry=r)
        self.encode = Histogram("sgalign_encode_seconds", "Encoder time per fragment", registry=r,
                                buckets=LATENCY_BUCKETS)
        self.merge = Histogram("sgalign_merge_seconds", "Map merge time", registry=r, buckets=LATENCY_BUCKETS)
        self.pairs = Counter("sgalign_pair_registrations", "Stored fragment pairs answered, by where their "
                             "registration came from", ("source",), registry=r)
        self._http = None

    def watch_index(self, size: Callable[[], int]) -> None:
        """Report ``size()`` as the index size at every scrape."""
        self.index_vectors.set_function(lambda: float(size()))

    def finished(self, method: str, code: grpc.StatusCode, seconds: float) -> None:
        self.requests.labels(method, code.name).inc()
        if code is not grpc.StatusCode.OK:
            self.errors.labels(method, code.name).inc()
        self.latency.labels(method).observe(seconds)

    def serve(self, port: int, host: str = "127.0.0.1") -> int:
        """Start the HTTP endpoint (``/metrics``); returns the bound port (``port`` 0 = any free one)."""
        self._http, _thread = start_http_server(port, addr=host, registry=self.registry)
        bound = int(self._http.server_port)
        log.info("metrics on http://%s:%d/metrics", host, bound)
        return bound

    def stop(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None


class TimedEncoder:
    """An encoder that records every ``encode`` call's duration; everything else is delegated."""

    def __init__(self, encoder, histogram: Histogram):  # noqa: ANN001 - a FragmentEncoder
        self._encoder, self._histogram = encoder, histogram

    def encode(self, fragment, *args):  # noqa: ANN001, ANN002, ANN201 - args: ProcessEncoder's serialized bytes
        start = time.perf_counter()
        try:
            return self._encoder.encode(fragment, *args)
        finally:
            self._histogram.observe(time.perf_counter() - start)

    def __getattr__(self, name: str):  # noqa: ANN204
        return getattr(self._encoder, name)


def _code_of(context: grpc.ServicerContext) -> grpc.StatusCode:
    code = context.code()
    return code if isinstance(code, grpc.StatusCode) else grpc.StatusCode.OK


def _method_name(full: str) -> str:
    return full.rsplit("/", 1)[-1] if full.startswith("/sgalign.") else full


class MetricsInterceptor(grpc.ServerInterceptor):
    """Counts and times every call (install it first, so it sees what later interceptors reject)."""

    def __init__(self, metrics: ServerMetrics):
        self.metrics = metrics

    def intercept_service(self, continuation, handler_call_details):  # noqa: ANN001, ANN201
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        method, m = _method_name(handler_call_details.method), self.metrics

        def timed(fn):  # noqa: ANN001, ANN202 - unary reply
            def call(request, context):  # noqa: ANN001, ANN202
                start = time.perf_counter()
                m.in_flight.labels(method).inc()
                code = grpc.StatusCode.UNKNOWN
                try:
                    reply = fn(request, context)
                    code = _code_of(context)
                    return reply
                except BaseException:
                    code = context.code() if isinstance(context.code(), grpc.StatusCode) else grpc.StatusCode.UNKNOWN
                    raise
                finally:
                    m.in_flight.labels(method).dec()
                    m.finished(method, code, time.perf_counter() - start)
            return call

        def timed_stream(fn):  # noqa: ANN001, ANN202 - streamed replies
            def call(request, context):  # noqa: ANN001, ANN202
                start = time.perf_counter()
                m.in_flight.labels(method).inc()
                code = grpc.StatusCode.UNKNOWN
                try:
                    yield from fn(request, context)
                    code = _code_of(context)
                except BaseException:
                    code = context.code() if isinstance(context.code(), grpc.StatusCode) else grpc.StatusCode.UNKNOWN
                    raise
                finally:
                    m.in_flight.labels(method).dec()
                    m.finished(method, code, time.perf_counter() - start)
            return call

        kw = dict(request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer)
        if handler.unary_unary is not None:
            return grpc.unary_unary_rpc_method_handler(timed(handler.unary_unary), **kw)
        if handler.unary_stream is not None:
            return grpc.unary_stream_rpc_method_handler(timed_stream(handler.unary_stream), **kw)
        if handler.stream_unary is not None:
            return grpc.stream_unary_rpc_method_handler(timed(handler.stream_unary), **kw)
        return grpc.stream_stream_rpc_method_handler(timed_stream(handler.stream_stream), **kw)


__all__ = ["MetricsInterceptor", "ServerMetrics", "TimedEncoder"]
