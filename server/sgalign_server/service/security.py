"""The server's security and operations settings (auth, TLS, metrics, limits) and their wiring.

:class:`Security` is one frozen value inside :class:`~sgalign_server.service.settings.Settings`;
:func:`add_serve_arguments` adds its flags to ``sgalign-server serve``; :func:`install` builds the
interceptors of one server (metrics first, so it also counts what the others reject; then the
decoding of request bytes; then auth; then request limits), checks the loopback rule before the port is bound, and starts the
metrics endpoint.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
from dataclasses import dataclass, field
from typing import Mapping

import grpc

from sgalign_server.service.auth import AuthInterceptor, AuthMode, Authenticator, check_bind
from sgalign_server.service.decoding import DecodingInterceptor
from sgalign_server.service.limits import RequestLimitsInterceptor, add_limit_arguments
from sgalign_server.service.metrics import MetricsInterceptor, ServerMetrics, TimedEncoder
from sgalign_server.service.tls import ServerTls

log = logging.getLogger(__name__)

ENV = {
    "auth": "SGALIGN_AUTH",
    "insecure": "SGALIGN_INSECURE",
    "tls_cert": "SGALIGN_TLS_CERT",
    "tls_key": "SGALIGN_TLS_KEY",
    "tls_client_ca": "SGALIGN_TLS_CLIENT_CA",
    "metrics_port": "SGALIGN_METRICS_PORT",
    "metrics_host": "SGALIGN_METRICS_HOST",
}


@dataclass(frozen=True)
class Security:
    """Args:
        auth: ``auto`` (tokens required as soon as one exists), ``required`` or ``off``.
        insecure: allow a non-loopback ``--host`` (and non-loopback peers) without authentication.
        tls: server certificate/key, and the client CA for mutual TLS.
        metrics_port: the Prometheus endpoint's port (None = no endpoint; 0 = any free port).
        metrics_host: where the endpoint listens (loopback by default).
        auth_cache_s: seconds a verified token (and "auth is on") is cached.
    """

    auth: AuthMode = AuthMode.auto
    insecure: bool = False
    tls: ServerTls = field(default_factory=ServerTls)
    metrics_port: int | None = None
    metrics_host: str = "127.0.0.1"
    auth_cache_s: float = 2.0


def add_serve_arguments(ap: argparse.ArgumentParser) -> None:
    """Flags of `serve` for auth, TLS, metrics and limits (defaults None: env, then built-in)."""
    g = ap.add_argument_group("security")
    g.add_argument("--auth", choices=[m.value for m in AuthMode], default=None,
                   help=f"token checking (env {ENV['auth']}; default auto: on as soon as a token exists)")
    g.add_argument("--insecure", action="store_const", const=True, default=None,
                   help=f"serve a non-loopback --host without authentication (env {ENV['insecure']}=1); logs a warning")
    g.add_argument("--tls-cert", default=None, help=f"PEM certificate chain of the server (env {ENV['tls_cert']})")
    g.add_argument("--tls-key", default=None, help=f"PEM private key of the server (env {ENV['tls_key']})")
    g.add_argument("--tls-client-ca", default=None,
                   help=f"PEM CA of client certificates: mutual TLS (env {ENV['tls_client_ca']})")
    g.add_argument("--metrics-port", type=int, default=None,
                   help=f"serve Prometheus metrics on this port (env {ENV['metrics_port']}; default none)")
    g.add_argument("--metrics-host", default=None, help=f"metrics address (env {ENV['metrics_host']}; default 127.0.0.1)")
    add_limit_arguments(ap.add_argument_group("limits"), skip=("--max-message-bytes",))


def security_from_args(args: argparse.Namespace, environ: Mapping[str, str] = os.environ) -> Security:
    def pick(name: str) -> str | None:
        value = getattr(args, name, None)
        if value is None:
            value = environ.get(ENV[name]) or None
        return value

    mode = pick("auth") or AuthMode.auto.value
    if mode not in {m.value for m in AuthMode}:
        raise ValueError(f"--auth ({ENV['auth']}): {mode!r} is not one of auto, required, off")
    insecure = pick("insecure")
    insecure = insecure is True or str(insecure).lower() in ("1", "true", "yes")
    port = pick("metrics_port")
    try:
        metrics_port = None if port is None else int(port)
    except ValueError:
        raise ValueError(f"--metrics-port ({ENV['metrics_port']}): must be an integer, got {port!r}") from None
    if metrics_port is not None and not 0 <= metrics_port <= 65535:
        raise ValueError(f"--metrics-port: {metrics_port} is not a TCP port")
    return Security(auth=AuthMode(mode), insecure=insecure,
                    tls=ServerTls(pick("tls_cert") or "", pick("tls_key") or "", pick("tls_client_ca") or ""),
                    metrics_port=metrics_port, metrics_host=pick("metrics_host") or "127.0.0.1")


@dataclass
class Installed:
    """What :func:`install` set up for one server."""

    interceptors: list[grpc.ServerInterceptor]
    metrics: ServerMetrics
    authenticator: Authenticator
    metrics_port: int | None = None

    def close(self) -> None:
        self.metrics.stop()


def install(settings, store, maps) -> Installed:  # noqa: ANN001 - Settings, Store, Maps
    """Interceptors, loopback check, metrics endpoint and encoder timing for one server."""
    from sgalign_server.service.access import AccessPolicy
    from sgalign_server.store.ownership import fragment_maps
    from sgalign_server.store.tokens import TokenRepository

    sec: Security = getattr(settings, "security", Security())
    authenticator = Authenticator(TokenRepository(store.engine), sec.auth, sec.auth_cache_s)
    check_bind(settings.host, authenticator.enabled(), sec.insecure)
    if sec.tls.enabled:
        from sgalign_server.service.tls import server_credentials

        server_credentials(sec.tls)  # fail at start on a missing or bad file
    metrics = ServerMetrics()
    metrics.watch_index(lambda: len(maps.index))
    maps.encoder = TimedEncoder(maps.encoder, metrics.encode)
    maps.metrics = metrics  # merge times and pair registrations (maps.py)
    limits = getattr(settings, "request_limits", None)
    interceptors: list[grpc.ServerInterceptor] = [
        MetricsInterceptor(metrics),
        DecodingInterceptor(),
        AuthInterceptor(authenticator, AccessPolicy(functools.partial(fragment_maps, store.engine)), sec.insecure),
    ]
    if limits is not None:
        interceptors.append(RequestLimitsInterceptor(limits))
    installed = Installed(interceptors, metrics, authenticator)
    if sec.metrics_port is not None:
        installed.metrics_port = metrics.serve(sec.metrics_port, sec.metrics_host)
    log.info("auth %s (%s), TLS %s", sec.auth.value, "on" if authenticator.enabled() else "off",
             "mutual" if sec.tls.mutual else ("on" if sec.tls.enabled else "off"))
    return installed


__all__ = ["ENV", "Installed", "Security", "add_serve_arguments", "install", "security_from_args"]
