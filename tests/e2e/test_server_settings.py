"""Server settings: flags over environment variables over defaults; bad values named."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from sgalign_server.cli import build_parser
from sgalign_server.service.settings import Settings


def _settings(argv: list[str], env: dict[str, str]) -> Settings:
    args = build_parser().parse_args(["serve", *argv])
    return Settings.from_args(args, env)


def test_flags_override_environment_over_defaults(tmp_path: Path) -> None:
    default = _settings([], {})
    assert (default.host, default.port, default.workers, default.model) == ("127.0.0.1", 50051, 8, "")
    assert default.db_url.startswith("sqlite:///") and default.db_url.endswith("sgalign-data/sgalign.db")
    env = {"SGALIGN_DATA_DIR": str(tmp_path), "SGALIGN_PORT": "6000", "SGALIGN_HOST": "0.0.0.0",
           "SGALIGN_DB": "postgresql+psycopg://u@h/db", "SGALIGN_WORKERS": "3", "SGALIGN_MODEL": "baseline"}
    from_env = _settings([], env)
    assert (from_env.data_dir, from_env.port, from_env.host, from_env.db_url, from_env.workers, from_env.model) == (
        tmp_path, 6000, "0.0.0.0", "postgresql+psycopg://u@h/db", 3, "baseline")
    assert from_env.snapshot_path == tmp_path / "index.faiss"
    flags = _settings(["--port", "0", "--workers", "2", "--db", "sqlite:////x.db", "--max-message-bytes", "1000"], env)
    assert (flags.port, flags.workers, flags.db_url, flags.max_message_bytes) == (0, 2, "sqlite:////x.db", 1000)
    assert default.warm_merge and not Settings().warm_merge  # serve warms the merge state; code opts in
    assert not _settings([], {"SGALIGN_WARM_MERGE": "0"}).warm_merge
    assert _settings(["--warm-merge", "1"], {"SGALIGN_WARM_MERGE": "0"}).warm_merge


def test_faiss_idle_threads_reach_the_index(tmp_path: Path) -> None:
    from sgalign_server.matching.baseline import BaselineEncoder
    from sgalign_server.service.app import create_server

    assert _settings([], {}).faiss_idle_threads == 1
    assert _settings([], {"SGALIGN_FAISS_IDLE_THREADS": "2"}).faiss_idle_threads == 2
    assert (_settings([], {}).nprobe, _settings([], {"SGALIGN_NPROBE": "8"}).nprobe) == (16, 8)
    settings = _settings(["--faiss-idle-threads", "2", "--nprobe", "4", "--data-dir", str(tmp_path), "--port", "0"], {})
    server, _ = create_server(settings, encoder=BaselineEncoder())
    try:
        assert (server.maps.index.threads, server.maps.index.idle_threads, server.maps.index.nprobe) == (1, 2, 4)
    finally:
        server.stop(0)
    again = _settings(["--nprobe", "8", "--data-dir", str(tmp_path), "--port", "0"], {})
    server, _ = create_server(again, encoder=BaselineEncoder())  # from the snapshot: the flag still wins
    try:
        assert server.maps.index.nprobe == 8
    finally:
        server.stop(0)


@pytest.mark.parametrize("env, message", [({"SGALIGN_PORT": "http"}, "--port"), ({"SGALIGN_PORT": "70000"}, "--port"),
                                          ({"SGALIGN_WORKERS": "0"}, "--workers"),
                                          ({"SGALIGN_FAISS_IDLE_THREADS": "0"}, "--faiss-idle-threads"),
                                          ({"SGALIGN_NPROBE": "0"}, "--nprobe"), ({"SGALIGN_NPROBE": "x"}, "--nprobe"),
                                          ({"SGALIGN_TORCH_THREADS": "0"}, "--torch-threads"),
                                          ({"SGALIGN_WARM_MERGE": "yes"}, "--warm-merge")])
def test_bad_values_are_named(env: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _settings([], env)


def test_settings_are_frozen() -> None:
    with pytest.raises(AttributeError):
        Settings().port = 1  # type: ignore[misc]
    assert isinstance(build_parser(), argparse.ArgumentParser)


def test_the_server_runs_numpy_blas_on_one_thread_and_torch_as_set(tmp_path: Path) -> None:
    """Request threads call numpy's BLAS concurrently: OpenBLAS's own threads (one per core by
    default) would fight over the cores, so the server limits every BLAS pool to one thread; the
    encoder's torch threads follow --torch-threads / SGALIGN_TORCH_THREADS."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from sgalign_server.matching.baseline import BaselineEncoder
    from sgalign_server.service.app import create_server

    import torch

    before = torch.get_num_threads()
    assert _settings([], {}).torch_threads == 1
    settings = _settings(["--data-dir", str(tmp_path), "--port", "0"], {"SGALIGN_TORCH_THREADS": "2"})
    try:
        with threadpool_limits(limits=2, user_api="blas"):  # restored after the test
            server, _ = create_server(settings, encoder=BaselineEncoder())
            try:
                pools = [p for p in threadpool_info() if p["user_api"] == "blas"]
                assert pools and all(p["num_threads"] == 1 for p in pools), pools
                assert torch.get_num_threads() == 2
            finally:
                server.stop(0)
    finally:
        torch.set_num_threads(before)
