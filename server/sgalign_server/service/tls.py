"""TLS and mutual TLS for the server: credentials from PEM files, and the binding of the port.

* ``cert`` + ``key``: the server presents this certificate chain (TLS, clients check it with their CA).
* ``client_ca`` as well: mutual TLS, every client must present a certificate signed by this CA
  (``require_client_auth``); a client without one fails the handshake (``UNAVAILABLE`` on its side).
* none: a plaintext port (fine on loopback; see docs/SECURITY.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import grpc


@dataclass(frozen=True)
class ServerTls:
    """PEM file paths; empty strings = not set."""

    cert: str = ""
    key: str = ""
    client_ca: str = ""

    @property
    def enabled(self) -> bool:
        return bool(self.cert or self.key or self.client_ca)

    @property
    def mutual(self) -> bool:
        return bool(self.client_ca)


def _read(path: str, flag: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{flag}: no such file {path!r}")
    data = p.read_bytes()
    if b"-----BEGIN" not in data:
        raise ValueError(f"{flag}: {path!r} is not a PEM file")
    return data


def server_credentials(tls: ServerTls) -> grpc.ServerCredentials:
    """The gRPC server credentials of ``tls`` (errors name the flag of a missing/bad file)."""
    if not (tls.cert and tls.key):
        raise ValueError("--tls-cert/--tls-key: TLS needs both the certificate chain and its private key")
    pair = (_read(tls.key, "--tls-key"), _read(tls.cert, "--tls-cert"))
    ca = _read(tls.client_ca, "--tls-client-ca") if tls.client_ca else None
    return grpc.ssl_server_credentials([pair], root_certificates=ca, require_client_auth=ca is not None)


def bind(server: grpc.Server, address: str, tls: ServerTls) -> int:
    """Add the listening port (TLS when configured); returns the bound port (0 = failed)."""
    if tls.enabled:
        return server.add_secure_port(address, server_credentials(tls))
    return server.add_insecure_port(address)


__all__ = ["ServerTls", "bind", "server_credentials"]
