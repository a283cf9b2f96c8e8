"""`sgalign-server serve`: run the map server until SIGINT/SIGTERM, then drain and stop."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    from sgalign_server.service.settings import ENV, Settings

    p = sub.add_parser("serve", help="run the gRPC map server",
                       description="Run the gRPC map server (flags override the SGALIGN_* environment variables).")
    Settings.add_arguments(p)
    p.add_argument("--host", default=None, help=f"address to listen on (env {ENV['host']}; default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help=f"port, 0 = any free one (env {ENV['port']}; default 50051)")
    p.add_argument("--workers", type=int, default=None, help=f"request threads (env {ENV['workers']}; default 8)")
    p.add_argument("--max-message-bytes", type=int, default=None,
                   help="unary message limit (default 4 MiB); bigger fragments come by UploadFragmentStream")
    p.add_argument("--overlap-threshold", type=float, default=None,
                   help="alignment score at which fragments overlap (default: the model's calibrated value, else 0.4)")
    from sgalign_server.service.security import add_serve_arguments

    add_serve_arguments(p)  # --auth, --insecure, --tls-*, --metrics-port, --max-* limits
    p.add_argument("--follow-interval-ms", type=float, default=None,
                   help=f"poll the store for other replicas' writes this often, 0 = never "
                   f"(env {ENV['follow_interval_ms']}; default 150)")
    p.add_argument("--index", choices=("faiss", "milvus"), default=None,
                   help=f"vector index backend (env {ENV['index']}; default faiss)")
    p.add_argument("--milvus-uri", default=None,
                   help=f"Milvus server URI or Milvus Lite file (env {ENV['milvus_uri']}; default <data-dir>/milvus.db)")
    p.add_argument("--faiss-idle-threads", type=int, default=None,
                   help=f"FAISS threads for a search that runs alone; concurrent searches use one each "
                        f"(env {ENV['faiss_idle_threads']}; default 1)")
    p.add_argument("--nprobe", type=int, default=None,
                   help=f"IVF lists probed per query once a map is above the exact size "
                        f"(env {ENV['nprobe']}; default 16; 8 is faster at a little recall)")
    p.add_argument("--torch-threads", type=int, default=None,
                   help=f"the encoder's torch threads, process-wide (env {ENV['torch_threads']}; default 1: "
                        "uploads encode concurrently)")
    p.add_argument("--encode-processes", type=int, default=None,
                   help=f"child processes running the encoder, 0 = in the server process "
                        f"(env {ENV['encode_processes']}; default 1 with two or more CPUs, else 0)")
    p.add_argument("--merge-process", type=int, choices=(0, 1), default=None,
                   help=f"1 = the map merge in a child process, 0 = in the server process "
                        f"(env {ENV['merge_process']}; default 1 with two or more CPUs, else 0)")
    p.add_argument("--warm-merge", type=int, choices=(0, 1), default=None,
                   help=f"1 = rebuild every stored map's merge state in the background at start, 0 = on each "
                        f"map's first use (env {ENV['warm_merge']}; default 1)")
    p.add_argument("--json-logs", action="store_true", help="every log line as JSON (request lines are JSON anyway)")
    p.set_defaults(func=run)


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"time": self.formatTime(record), "level": record.levelname, "logger": record.name,
               "message": record.getMessage()}
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out)


def run(args: argparse.Namespace) -> int:
    from sgalign_server.process_tuning import settle_gc
    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    if args.json_logs:
        for handler in logging.getLogger().handlers:
            handler.setFormatter(_JsonFormatter())
    settings = Settings.from_args(args)
    server, port = create_server(settings)
    settle_gc()  # start-up done (the model, the index, the children): see process_tuning
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    print(f"sgalign-server listening on {settings.host}:{port}", flush=True)
    stop.wait()
    log.info("draining (grace %.0f s)", settings.grace_s)
    server.stop()
    return 0
