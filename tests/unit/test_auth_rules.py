"""The loopback rule, bearer parsing and the token cache (service/auth.py)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from sgalign_server.service.auth import (
    AuthMode, Authenticator, bearer_token, check_bind, is_loopback_host, is_loopback_peer,
)
from sgalign_server.store.db import make_engine, migrate, sqlite_url
from sgalign_server.store.tokens import TokenRepository


@pytest.mark.parametrize("peer, local", [
    ("ipv4:127.0.0.1:5000", True), ("ipv4:127.8.9.1:1", True), ("ipv6:[::1]:443", True),
    ("ipv6:[::ffff:127.0.0.1]:9", True), ("unix:/tmp/s", True), ("ipv4:192.0.2.2:5000", False),
    ("ipv6:[fd00::2]:1", False), ("ipv6:[::ffff:10.0.0.1]:9", False), ("ipv4:0.0.0.0:1", False), ("", False),
    ("weird", False),
])
def test_loopback_peers(peer: str, local: bool) -> None:
    assert is_loopback_peer(peer) is local


@pytest.mark.parametrize("host, local", [("127.0.0.1", True), ("localhost", True), ("[::1]", True), ("::1", True),
                                         ("0.0.0.0", False), ("[::]", False), ("192.0.2.2", False),
                                         ("example.org", False)])
def test_loopback_hosts(host: str, local: bool) -> None:
    assert is_loopback_host(host) is local


def test_binding_beyond_loopback_needs_auth_or_insecure(caplog) -> None:  # noqa: ANN001
    check_bind("127.0.0.1", False, False)
    check_bind("0.0.0.0", True, False)
    with pytest.raises(ValueError, match="--insecure"):
        check_bind("0.0.0.0", False, False)
    with caplog.at_level(logging.WARNING, logger="sgalign_server.auth"):
        check_bind("0.0.0.0", False, True)
    assert "WITHOUT authentication" in caplog.text


def test_bearer_token() -> None:
    assert bearer_token([("authorization", "Bearer abc")]) == "abc"
    assert bearer_token([("authorization", "bearer  abc ")]) == "abc"
    assert bearer_token([("authorization", "Basic abc")]) == ""
    assert bearer_token([("x", "y")]) is None and bearer_token(None) is None


def test_authenticator_modes_and_cache(tmp_path: Path) -> None:
    engine = make_engine(sqlite_url(tmp_path))
    migrate(engine)
    repo = TokenRepository(engine)
    auto = Authenticator(repo, AuthMode.auto, cache_s=0)
    assert not auto.enabled()
    assert Authenticator(repo, AuthMode.required).enabled() and not Authenticator(repo, AuthMode.off).enabled()
    new = repo.create("lab", "reader")
    assert auto.enabled()  # the first token turns auth on (after the cache time; 0 here)
    cached = Authenticator(repo, AuthMode.auto, cache_s=3600)
    assert cached.verify(new.text) is not None
    repo.revoke(new.info.token_id)
    assert auto.verify(new.text) is None
    assert cached.verify(new.text) is not None  # within its cache time the old answer stands
    assert not auto.enabled()
    engine.dispose()


def test_serve_security_flags_and_environment(tmp_path: Path) -> None:
    from sgalign_server.cli import build_parser
    from sgalign_server.service.settings import Settings

    def settings(argv: list[str], env: dict[str, str]):  # noqa: ANN202
        return Settings.from_args(build_parser().parse_args(["serve", "--data-dir", str(tmp_path), *argv]), env)

    s = settings(["--auth", "required", "--tls-cert", "c.pem", "--metrics-port", "9100"],
                 {"SGALIGN_TLS_KEY": "k.pem", "SGALIGN_INSECURE": "1", "SGALIGN_TLS_CERT": "env.pem"})
    sec = s.security
    assert sec.auth is AuthMode.required and sec.insecure and sec.metrics_port == 9100
    assert (sec.tls.cert, sec.tls.key, sec.tls.client_ca) == ("c.pem", "k.pem", "") and not sec.tls.mutual
    d = settings([], {}).security
    assert d.auth is AuthMode.auto and not d.insecure and d.metrics_port is None and not d.tls.enabled
    assert settings(["--insecure"], {}).security.insecure
    for argv, env in ((["--metrics-port", "70000"], {}), ([], {"SGALIGN_AUTH": "maybe"})):
        with pytest.raises(ValueError, match="--metrics-port|--auth"):
            settings(argv, env)
