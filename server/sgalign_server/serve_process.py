"""`sgalign-server serve` as a child process, for crash, replica and load tests and benchmarks.

Nothing runs at import. :class:`ServeProcess` starts ``python -m sgalign_server.cli serve`` on
port 0, reads the port from its "listening on" line, and can stop it gracefully (SIGTERM: drain,
save the index snapshot) or kill it (SIGKILL: nothing saved, as in a crash).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

_LISTENING = "sgalign-server listening on "


class ServeProcess:
    """Args:
        data_dir: the server's --data-dir.
        db: a database URL ("" = SQLite in ``data_dir``).
        log_path: where the child's stderr (its log) goes; default ``<data_dir>.log``.
        extra: more `serve` flags.
    """

    def __init__(self, data_dir: Path, db: str = "", *, model: str = "baseline", workers: int = 8,
                 log_path: Path | None = None, extra: Sequence[str] = ()):
        self.data_dir, self.db, self.model, self.workers = Path(data_dir), db, model, workers
        self.log_path = Path(log_path) if log_path is not None else self.data_dir.with_suffix(".log")
        self.extra = list(extra)
        self.proc: subprocess.Popen | None = None
        self.port = 0

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 60.0) -> "ServeProcess":
        cmd = [sys.executable, "-m", "sgalign_server.cli", "serve", "--data-dir", str(self.data_dir),
               "--host", "127.0.0.1", "--port", "0", "--model", self.model, "--workers", str(self.workers),
               *(["--db", self.db] if self.db else []), *self.extra]
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "a")  # noqa: SIM115 - the child keeps it
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env)
        log.close()
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self.proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout_s)
        if not line or not line[0].startswith(_LISTENING):
            self.kill()
            tail = self.log_path.read_text()[-2000:]
            raise RuntimeError(f"serve did not start ({line[0] if line else 'timeout'}); log tail:\n{tail}")
        self.port = int(line[0].strip().rsplit(":", 1)[1])
        return self

    def kill(self) -> None:
        """SIGKILL, as a crash: no drain, no snapshot."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self._reap()

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM (drain, save the snapshot) and wait; returns the exit code."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return -9
        finally:
            self._reap()

    def _reap(self) -> None:
        if self.proc is not None:
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                pass
            if self.proc.stdout is not None:
                self.proc.stdout.close()
            self.proc = None

    def __enter__(self) -> "ServeProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def wait_until(predicate, timeout_s: float, interval_s: float = 0.01) -> float:  # noqa: ANN001
    """Poll ``predicate()`` until true; returns the seconds it took (raises TimeoutError)."""
    start = time.perf_counter()
    while True:
        if predicate():
            return time.perf_counter() - start
        if time.perf_counter() - start > timeout_s:
            raise TimeoutError(f"condition not met in {timeout_s} s")
        time.sleep(interval_s)
