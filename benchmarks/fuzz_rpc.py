"""Fuzz every MapService RPC with 10,000 property-based calls (hypothesis) against a real server
process (`sgalign-server serve`, SQLite in a temporary data dir, no auth on loopback).

The cases come from tests/e2e/fuzz_cases.py: random and malformed requests (NaN/Inf, wrong byte
lengths, huge counts, unknown ids, empty everything) and raw bytes on the wire (truncated,
bit-flipped, random, invalid UTF-8 in string fields). Counted: calls, status codes per RPC, codes
outside the documented set, rejected calls that changed the store (its change sequence), and
whether the server process is still alive and SERVING at the end.

    .venv/bin/python benchmarks/fuzz_rpc.py [--calls 10000] [--seed 0] [--with-token] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "e2e"))

from fuzz_cases import ALLOWED, ALLOWED_WITH_TOKEN, KIND, FuzzTally, cases, run_case  # noqa: E402


def start_server(data_dir: Path, log_path: str | None) -> tuple[subprocess.Popen, int]:
    log = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115 - lives as long as the server
    proc = subprocess.Popen(
        [sys.executable, "-m", "sgalign_server.cli", "--log-level", "WARNING", "serve", "--data-dir", str(data_dir),
         "--port", "0", "--model", "baseline", "--workers", "4"],
        stdout=subprocess.PIPE, stderr=log, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    line = proc.stdout.readline()
    if "listening on" not in line:
        proc.kill()
        raise RuntimeError(f"server did not start: {line!r}")
    return proc, int(line.rsplit(":", 1)[1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the figures to this file")
    ap.add_argument("--with-token", action="store_true",
                    help="auth on: every call carries a writer token of map 'lab' (PERMISSION_DENIED is documented "
                         "then; a reply naming another map would be INTERNAL)")
    ap.add_argument("--server-log", default=None, help="write the server's log (WARNING and up) to this file")
    args = ap.parse_args()

    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from hypothesis import HealthCheck, Phase, given, seed, settings

    from sgalign_server.store.repository import Store

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        metadata, allowed = (), ALLOWED
        if args.with_token:
            from sgalign_server.store.db import make_engine, migrate
            from sgalign_server.store.tokens import TokenRepository

            engine = make_engine(Store.sqlite_url(data))
            migrate(engine)
            metadata = (("authorization", f"Bearer {TokenRepository(engine).create('lab', 'writer').text}"),)
            allowed = ALLOWED_WITH_TOKEN
            engine.dispose()
        proc, port = start_server(data, args.server_log)
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        store = Store.open(Store.sqlite_url(data))
        tally = FuzzTally()

        @seed(args.seed)
        @settings(max_examples=args.calls, deadline=None, database=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(cases())
        def fuzz(case) -> None:  # noqa: ANN001
            run_case(channel, store, case, tally, metadata=metadata, allowed=allowed)

        start = time.perf_counter()
        fuzz()
        seconds = time.perf_counter() - start
        alive = proc.poll() is None
        status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10).status \
            if alive else None
        serving = status == health_pb2.HealthCheckResponse.SERVING
        fragments = len(store.list_fragments())
        store.close()
        channel.close()
        proc.terminate()
        proc.wait(timeout=30)

    by_method = {m: {} for m in sorted(KIND)}
    for (m, code), n in sorted(tally.codes.items()):
        by_method[m][code] = n
    result = {
        "calls": tally.calls, "seconds": round(seconds, 1), "unexpected_codes": len(tally.unexpected),
        "rejected_calls_that_changed_the_store": len(tally.store_changed), "server_alive": alive,
        "serving_at_end": serving, "fragments_stored_by_accepted_uploads": fragments, "codes": by_method,
        "unexpected_examples": tally.unexpected[:20], "seed": args.seed, "with_token": args.with_token,
    }
    print(f"{tally.calls} calls in {seconds:.0f} s; unexpected codes {len(tally.unexpected)}; rejected calls that "
          f"changed the store {len(tally.store_changed)}; server alive {alive}, serving {serving}")
    for m, codes in by_method.items():
        print(f"  {m:<22} " + ", ".join(f"{c} {n}" for c, n in sorted(codes.items(), key=lambda kv: -kv[1])))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    ok = not tally.unexpected and not tally.store_changed and alive and serving
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
