"""The server's settings: one frozen value built from flags, environment variables and defaults.

Precedence: a flag given on the command line, else the environment variable, else the default.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

from sgalign_client.fragment import DEFAULT_LIMITS, Limits

if TYPE_CHECKING:
    from sgalign_server.service.limits import RequestLimits
    from sgalign_server.service.security import Security

#: Environment variables read by :meth:`Settings.from_args` (flag name -> variable).
ENV = {
    "data_dir": "SGALIGN_DATA_DIR",
    "db": "SGALIGN_DB",
    "host": "SGALIGN_HOST",
    "port": "SGALIGN_PORT",
    "workers": "SGALIGN_WORKERS",
    "model": "SGALIGN_MODEL",
    "follow_interval_ms": "SGALIGN_FOLLOW_INTERVAL_MS",
    "index": "SGALIGN_INDEX",
    "milvus_uri": "SGALIGN_MILVUS_URI",
    "faiss_idle_threads": "SGALIGN_FAISS_IDLE_THREADS",
    "nprobe": "SGALIGN_NPROBE",
    "torch_threads": "SGALIGN_TORCH_THREADS",
    "encode_processes": "SGALIGN_ENCODE_PROCESSES",
    "merge_process": "SGALIGN_MERGE_PROCESS",
    "warm_merge": "SGALIGN_WARM_MERGE",
}


@dataclass(frozen=True)
class Settings:
    """Everything :func:`sgalign_server.service.app.create_server` needs.

    Args:
        data_dir: folder of the embedded SQLite store and the index snapshot.
        db: database URL; empty = ``sqlite:///<data_dir>/sgalign.db``.
        host, port: where to listen (port 0 picks a free one).
        workers: request threads (searches run concurrently; writes serialise in the store/index).
        model: ``"baseline"``, ``"shipped"``, a checkpoint path, or ``""`` for the shipped model when it is
            installed (else the baseline).
        max_message_bytes: the unary message limit both ways; bigger fragments use the stream.
        max_stream_bytes: the largest serialized fragment a stream may carry.
        limits: per-fragment size limits (nodes, points, strings, ...).
        request_limits: bounds of a request's own numbers (top_k, max_results, page_size, ...).
        security: auth mode, --insecure, TLS files, metrics endpoint (service/security.py).
        overlap_threshold: the alignment score at which fragments overlap; None = the model's
            calibrated value (or 0.4, SGAligner's, when it has none).
        grace_s: seconds in-flight calls get to finish on shutdown.
        index_snapshot: the FAISS snapshot file; empty = ``<data_dir>/index.faiss``.
        faiss_threads: OpenMP threads per FAISS search. 1 by default: requests already run in
            parallel, and on a small shared machine OpenMP's spinning threads made one 30-query
            search over 1,200 vectors 40x slower (30 ms instead of 0.7 ms, 2 cores).
        faiss_idle_threads: OpenMP threads for a search that runs while no other search is in
            flight (a 30-node query against 1M vectors at nprobe 8: 20-28 ms on one thread, 11-14 ms
            on two; docs/BENCHMARKS.md "Index"). 1 by default.
        torch_threads: the encoder's torch intra-op threads (process-wide). 1 by default: uploads
            encode concurrently, and at load 3.5 on 2 cores one thread encoded a 30-node P+S+T+R
            fragment in 24 ms against 70 ms with two (docs/BENCHMARKS.md, Upload).
        encode_processes: child processes that run the encoder (service/encode_process.py), so
            that encoding runs on another core than this process's merges and summaries (threads of
            one process share one GIL); 0 = encode in this process. 0 for a Settings built in code;
            ``serve`` defaults to 1 on a machine with at least two CPUs, else 0.
        merge_process: 1 = the map merge state in a child process (merge_process.py) that reads
            the same database, so merges run on another core than this process's other work; 0 =
            in this process. 0 for a Settings built in code; ``serve`` defaults to 1 on a machine
            with at least two CPUs, else 0.
        warm_merge: rebuild every stored map's merge state from the store in the background right
            after the server starts (map_merge.py ``MapMerger.warm``: merge records replayed, the
            rest merged again), instead of on the map's first use, which the first upload to it
            after a restart would otherwise wait for (about 1 s for a map of 100 fragments with
            records, 5 s without). False for a Settings built in code; ``serve`` defaults to True.
        nprobe: IVF lists probed per query (maps above the exact size). 16 by default (recall@10
            0.99 on real embeddings); 8 is 1.1-1.5x faster at recall 0.98 (docs/BENCHMARKS.md "Index").
        follow_interval_s: how often the index follower polls the store for other replicas'
            writes (index/follower.py); 0 = no follower.
        index_backend: "faiss" (in process, the default) or "milvus" (index/milvus_index.py).
        milvus_uri: the Milvus server (``http://host:19530``) or a Milvus Lite file; empty =
            ``<data_dir>/milvus.db``.
    """

    data_dir: Path = Path("./sgalign-data")
    db: str = ""
    host: str = "127.0.0.1"
    port: int = 50051
    workers: int = 8
    model: str = ""
    max_message_bytes: int = 4 * 1024 * 1024
    max_stream_bytes: int = 512 * 1024 * 1024
    limits: Limits = field(default=DEFAULT_LIMITS)
    overlap_threshold: float | None = None
    grace_s: float = 10.0
    index_snapshot: str = ""
    faiss_threads: int = 1
    faiss_idle_threads: int = 1  # OpenMP threads for a FAISS search that runs alone (e.g. 2 on a quiet 2-core host)
    nprobe: int = 16
    torch_threads: int = 1
    encode_processes: int = 0
    merge_process: int = 0
    warm_merge: bool = False
    follow_interval_s: float = 0.15
    index_backend: str = "faiss"
    milvus_uri: str = ""
    request_limits: "RequestLimits" = field(default_factory=lambda: _default_request_limits())
    security: "Security" = field(default_factory=lambda: _default_security())

    @property
    def db_url(self) -> str:
        from sgalign_server.store.db import sqlite_url

        return self.db or sqlite_url(self.data_dir)

    @property
    def snapshot_path(self) -> Path:
        return Path(self.index_snapshot) if self.index_snapshot else self.data_dir / "index.faiss"

    @staticmethod
    def add_arguments(ap: argparse.ArgumentParser) -> None:
        """The flags shared by `serve` and `reindex` (defaults None: the environment fills them)."""
        ap.add_argument("--data-dir", default=None, help=f"data folder (env {ENV['data_dir']}; default ./sgalign-data)")
        ap.add_argument("--db", default=None, help=f"database URL, e.g. postgresql+psycopg://user@host/db "
                        f"(env {ENV['db']}; default SQLite in the data folder)")
        ap.add_argument("--model", default=None, help=f"'baseline', 'shipped' or a checkpoint path (env {ENV['model']}; "
                        "default: the shipped model when installed, else the baseline)")

    @classmethod
    def from_args(cls, args: argparse.Namespace, environ: Mapping[str, str] = os.environ) -> "Settings":
        def pick(name: str, default):  # noqa: ANN001, ANN202
            value = getattr(args, name, None)
            if value is None:
                value = environ.get(ENV[name]) if name in ENV else None
            return default if value is None or value == "" else value

        try:
            port, workers = int(pick("port", cls.port)), int(pick("workers", cls.workers))
        except ValueError as e:
            raise ValueError(f"--port/--workers must be integers: {e}") from None
        if not 0 <= port <= 65535:
            raise ValueError(f"--port: {port} is not a TCP port")
        if workers < 1:
            raise ValueError(f"--workers: must be >= 1, got {workers}")
        from sgalign_server.service.limits import limits_from_args
        from sgalign_server.service.security import security_from_args

        follow_ms = _finite("--follow-interval-ms", pick("follow_interval_ms", cls.follow_interval_s * 1000))
        if follow_ms < 0:
            raise ValueError(f"--follow-interval-ms: must be >= 0, got {follow_ms}")
        threshold = getattr(args, "overlap_threshold", None)
        if threshold is not None:
            threshold = _finite("--overlap-threshold", threshold)
            if not -1 <= threshold <= 1:
                raise ValueError(f"--overlap-threshold: must lie in [-1, 1], got {threshold}")
        index_backend = str(pick("index", cls.index_backend))
        if index_backend not in ("faiss", "milvus"):
            raise ValueError(f"--index: 'faiss' or 'milvus', got {index_backend!r}")
        def at_least_one(name: str) -> int:
            flag = "--" + name.replace("_", "-")
            try:
                value = int(pick(name, getattr(cls, name)))
            except ValueError as e:
                raise ValueError(f"{flag} must be an integer: {e}") from None
            if value < 1:
                raise ValueError(f"{flag}: must be >= 1, got {value}")
            return value

        idle_threads, nprobe, torch_threads = (at_least_one(n) for n in ("faiss_idle_threads", "nprobe", "torch_threads"))
        from sgalign_server.service.child import children_default

        try:
            encode_processes = int(pick("encode_processes", children_default()))
        except ValueError as e:
            raise ValueError(f"--encode-processes must be an integer: {e}") from None
        if encode_processes < 0:
            raise ValueError(f"--encode-processes: must be >= 0, got {encode_processes}")
        merge_process = str(pick("merge_process", children_default())).strip()
        if merge_process not in ("0", "1"):
            raise ValueError(f"--merge-process: 0 or 1, got {merge_process!r}")
        warm_merge = str(pick("warm_merge", "1")).strip()
        if warm_merge not in ("0", "1"):
            raise ValueError(f"--warm-merge: 0 or 1, got {warm_merge!r}")
        limits, request_limits, sizes = limits_from_args(args, environ)
        max_message = sizes.get("max_message_bytes", cls.max_message_bytes)
        return cls(
            limits=limits, request_limits=request_limits, security=security_from_args(args, environ),
            max_stream_bytes=sizes.get("max_stream_bytes", cls.max_stream_bytes),
            data_dir=Path(pick("data_dir", str(cls.data_dir))), db=pick("db", ""), host=pick("host", cls.host),
            port=port, workers=workers, model=pick("model", ""), max_message_bytes=int(max_message),
            overlap_threshold=threshold,
            follow_interval_s=follow_ms / 1000, index_backend=index_backend, milvus_uri=pick("milvus_uri", ""),
            faiss_idle_threads=idle_threads, nprobe=nprobe, torch_threads=torch_threads,
            encode_processes=encode_processes, merge_process=int(merge_process), warm_merge=warm_merge == "1",
        )


def _finite(flag: str, value) -> float:  # noqa: ANN001 - a flag's float or an environment string
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{flag}: must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{flag}: must be finite, got {number}")
    return number


def _default_request_limits():  # noqa: ANN202 - see sgalign_server.service.limits
    from sgalign_server.service.limits import RequestLimits

    return RequestLimits()


def _default_security():  # noqa: ANN202 - see sgalign_server.service.security
    from sgalign_server.service.security import Security

    return Security()
