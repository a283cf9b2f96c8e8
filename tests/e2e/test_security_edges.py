"""TLS and mutual TLS, the loopback rule with a real non-loopback peer, and the metrics endpoint,
each against a real server on port 0 (SQLite in tmp_path)."""

from __future__ import annotations

import dataclasses
import shutil
import socket
import subprocess
import urllib.request
from pathlib import Path

import grpc
import pytest

from sgalign.v1 import map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
from sgalign_client.client import ClientTls, MapClient

from map_fixtures import make_fragment, make_room, sqlite_settings


def _settings(tmp_path: Path, **changes):  # noqa: ANN202
    return dataclasses.replace(sqlite_settings(tmp_path / "data"), **changes)


def _security(**kw):  # noqa: ANN202
    from sgalign_server.service.security import Security

    return Security(**kw)


def _non_loopback_ip() -> str | None:
    """An address of this machine that is not loopback (connecting to it makes a non-loopback peer)."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.123", 9))  # no packet is sent; picks the outgoing interface
            ip = s.getsockname()[0]
    except OSError:
        return None
    return None if ip.startswith("127.") or ip == "0.0.0.0" else ip


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, str]:  # noqa: ANN001
    """A CA, a server certificate for 127.0.0.1/localhost and a client certificate (openssl)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("pki")

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=sgalign test CA")
    for name, ext in (("server", "subjectAltName=IP:127.0.0.1,DNS:localhost"), ("client", "extendedKeyUsage=clientAuth")):
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        (d / f"{name}.ext").write_text(ext + "\n")
        ssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    return {k: str(d / k) for k in ("ca.pem", "server.pem", "server.key", "client.pem", "client.key")}


def _serve(settings, encoder):  # noqa: ANN001, ANN202
    from sgalign_server.service.app import create_server

    server, port = create_server(settings, encoder=encoder)
    server.start()
    return server, port


def test_tls_and_mutual_tls(tmp_path: Path, pki: dict[str, str], baseline_encoder) -> None:  # noqa: ANN001
    from sgalign_server.service.tls import ServerTls

    tls = ServerTls(cert=pki["server.pem"], key=pki["server.key"])
    server, port = _serve(_settings(tmp_path / "tls", security=_security(tls=tls)), baseline_encoder)
    try:
        with MapClient(f"127.0.0.1:{port}", tls=ClientTls(ca=pki["ca.pem"]), timeout=10) as c:
            assert c.list_maps() == []
        with MapClient(f"127.0.0.1:{port}", timeout=3) as plain, pytest.raises(grpc.RpcError) as err:
            plain.list_maps()
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        server.stop(grace=0)
    mutual = ServerTls(cert=pki["server.pem"], key=pki["server.key"], client_ca=pki["ca.pem"])
    server, port = _serve(_settings(tmp_path / "mtls", security=_security(tls=mutual)), baseline_encoder)
    try:
        full = ClientTls(ca=pki["ca.pem"], cert=pki["client.pem"], key=pki["client.key"])
        with MapClient(f"127.0.0.1:{port}", tls=full, timeout=10) as c:
            assert c.upload(make_fragment(make_room(1, n=6), range(6))).created
        with MapClient(f"127.0.0.1:{port}", tls=ClientTls(ca=pki["ca.pem"]), timeout=3) as no_cert, \
                pytest.raises(grpc.RpcError) as err:
            no_cert.list_maps()
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        server.stop(grace=0)


def test_cli_tls_flags(tmp_path: Path, pki: dict[str, str], baseline_encoder, capsys) -> None:  # noqa: ANN001
    from sgalign_client.cli import main
    from sgalign_server.service.tls import ServerTls

    mutual = ServerTls(cert=pki["server.pem"], key=pki["server.key"], client_ca=pki["ca.pem"])
    server, port = _serve(_settings(tmp_path, security=_security(tls=mutual)), baseline_encoder)
    try:
        assert main(["--server", f"127.0.0.1:{port}", "--tls-ca", pki["ca.pem"], "--tls-cert", pki["client.pem"],
                     "--tls-key", pki["client.key"], "fragments", "--maps", "--json"]) == 0
        assert capsys.readouterr().out.strip() == "[]"
    finally:
        server.stop(grace=0)


def test_missing_tls_file_fails_at_start(tmp_path: Path, baseline_encoder) -> None:  # noqa: ANN001
    from sgalign_server.service.app import create_server
    from sgalign_server.service.tls import ServerTls

    bad = _security(tls=ServerTls(cert=str(tmp_path / "nope.pem"), key=str(tmp_path / "nope.key")))
    with pytest.raises(ValueError, match="--tls-key|--tls-cert"):
        create_server(_settings(tmp_path, security=bad), encoder=baseline_encoder)


def test_non_loopback_bind_and_peers(tmp_path: Path, baseline_encoder) -> None:  # noqa: ANN001
    from sgalign_server.service.app import create_server
    from sgalign_server.store.db import make_engine, migrate
    from sgalign_server.store.tokens import TokenRepository

    with pytest.raises(ValueError, match="--insecure"):  # no token, no --insecure: refuses to listen
        create_server(_settings(tmp_path / "a", host="0.0.0.0"), encoder=baseline_encoder)
    ip = _non_loopback_ip()
    if ip is None:
        pytest.skip("this machine has no non-loopback IPv4 address")
    settings = _settings(tmp_path / "b", host="0.0.0.0", security=_security(auth_cache_s=0.0))
    engine = make_engine(settings.db_url)
    migrate(engine)
    repo = TokenRepository(engine)
    token = repo.create("lab", "reader")
    server, port = _serve(settings, baseline_encoder)  # a token exists: auth is on, any address may bind
    try:
        md = (("authorization", f"Bearer {token.text}"),)
        remote = pb_grpc.MapServiceStub(grpc.insecure_channel(f"{ip}:{port}"))
        local = pb_grpc.MapServiceStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
        assert remote.ListMaps(pb.ListMapsRequest(), metadata=md, timeout=10) is not None
        with pytest.raises(grpc.RpcError) as err:
            remote.ListMaps(pb.ListMapsRequest(), timeout=10)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        repo.revoke(token.info.token_id)  # no active token left: auth is off, loopback only
        with pytest.raises(grpc.RpcError) as err:
            remote.ListMaps(pb.ListMapsRequest(), timeout=10)
        assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED and "loopback" in err.value.details()
        assert local.ListMaps(pb.ListMapsRequest(), timeout=10) is not None
    finally:
        server.stop(grace=0)
        engine.dispose()
    server, port = _serve(_settings(tmp_path / "c", host="0.0.0.0", security=_security(insecure=True)), baseline_encoder)
    try:  # --insecure: anyone who reaches it is served
        remote = pb_grpc.MapServiceStub(grpc.insecure_channel(f"{ip}:{port}"))
        assert remote.ListMaps(pb.ListMapsRequest(), timeout=10) is not None
    finally:
        server.stop(grace=0)


def test_metrics_endpoint(tmp_path: Path, baseline_encoder) -> None:  # noqa: ANN001
    server, port = _serve(_settings(tmp_path, security=_security(metrics_port=0)), baseline_encoder)
    try:
        metrics_port = server.security.metrics_port
        with MapClient(f"127.0.0.1:{port}", timeout=10) as c:
            c.upload(make_fragment(make_room(2, n=8), range(8)))
            second = c.upload(make_fragment(make_room(2, n=8), range(8), session="robot2", seed=5))
            c.overlap(second.fragment.fragment_id, map_id="lab")  # the merge's registration, kept
            c.list_maps()
            with pytest.raises(grpc.RpcError):
                c.get_fragment("999")
        text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10).read().decode()
    finally:
        server.stop(grace=0)
    assert 'sgalign_rpc_requests_total{code="OK",method="ListMaps"} 1.0' in text
    assert 'sgalign_rpc_errors_total{code="NOT_FOUND",method="GetFragment"} 1.0' in text
    assert 'sgalign_rpc_latency_seconds_count{method="UploadFragment"} 2.0' in text
    assert "sgalign_index_vectors 16.0" in text
    assert "sgalign_encode_seconds_count 2.0" in text
    assert "sgalign_merge_seconds_count 2.0" in text
    assert 'sgalign_pair_registrations_total{source="merge"} 1.0' in text  # the second upload's summary
    assert 'sgalign_pair_registrations_total{source="kept"} 1.0' in text  # ScoreOverlap
