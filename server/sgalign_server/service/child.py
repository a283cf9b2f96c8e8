"""A helper process of the server: request/reply over a socket, for work that must not share the
server's GIL (service/encode_process.py: the encoder; merge_process.py: the map merge).

Each child is a fresh interpreter (``python -m <module> FD``), not multiprocessing's spawn (which
re-runs the parent's ``__main__`` script) nor a fork (gRPC's and the locks' threads). The parent
sends one setup value, the child answers ``("ready", info)`` or ``("error", traceback)``, then
serves ``(id, request)`` -> ``(id, ok, value)`` one request at a time, in arrival order, until
the socket closes (the server's stop or its exit of any kind, SIGKILL included).
"""

from __future__ import annotations

import itertools
import logging
import os
import pickle
import socket
import subprocess
import sys
import threading
import traceback
from concurrent.futures import Future
from multiprocessing.connection import Connection
from typing import Any, Callable

log = logging.getLogger(__name__)

#: Environment of a child: the parent's log level and the child's name (for its log lines).
CHILD_LOG_LEVEL_ENV = "SGALIGN_CHILD_LOG_LEVEL"
CHILD_NAME_ENV = "SGALIGN_CHILD_NAME"


def children_default() -> int:
    """The server's default for its child processes (encoder, merge): 1 where there are at least
    two CPUs, for them to run beside the server process; else 0 (all in process)."""
    return 1 if (os.cpu_count() or 1) >= 2 else 0


class Child:
    """The parent's side of one child process: its socket and the calls not answered yet.
    Thread-safe; :meth:`call` from any thread."""

    def __init__(self, module: str, setup: Any, timeout_s: float = 600.0, name: str = "child"):
        self.name = name
        ours, theirs = socket.socketpair()
        try:
            # the child logs to the same stderr at this process's level (``serve --log-level``)
            env = {**os.environ, CHILD_LOG_LEVEL_ENV: logging.getLevelName(logging.getLogger().getEffectiveLevel()),
                   CHILD_NAME_ENV: name}
            self.proc = subprocess.Popen([sys.executable, "-m", module, str(theirs.fileno())],
                                         pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=env)
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        self.sock = ours  # kept for shutdown(), which also wakes the reader thread's recv
        self.conn = Connection(os.dup(ours.fileno()))
        self.pending: dict[int, Future] = {}
        # Two locks: ``lock`` guards ``pending`` and ``alive`` and is never held across I/O;
        # ``send_lock`` orders whole messages. A send blocks while the child's socket buffer is
        # full, and the child drains it only once its replies are read: the reader never waits on it.
        self.lock = threading.Lock()
        self.send_lock = threading.Lock()
        self.alive = False
        self.reader: threading.Thread | None = None
        self._ids = itertools.count()
        try:
            self.conn.send(setup)
            if not self.conn.poll(timeout_s):
                raise RuntimeError(f"the {name} process did not start within {timeout_s:.0f} s")
            try:
                kind, info = self.conn.recv()
            except (EOFError, OSError):
                raise RuntimeError(f"the {name} process exited while starting") from None
            if kind != "ready":
                raise RuntimeError(f"the {name} process could not start:\n{info}")
        except BaseException:
            self.close()
            raise
        self.info = info
        self.alive = True
        self.reader = threading.Thread(target=self._read, name=f"{name}-reply", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        while True:
            try:
                rid, ok, value = self.conn.recv()
            except (EOFError, OSError):
                break
            with self.lock:
                fut = self.pending.pop(rid, None)
            if fut is not None:
                fut.set_result(value) if ok else fut.set_exception(value)
        with self.lock:
            self.alive = False
            lost, self.pending = list(self.pending.values()), {}
        for fut in lost:
            fut.set_exception(RuntimeError(f"the {self.name} process exited before replying"))

    def submit(self, request: Any) -> Future:
        fut: Future = Future()
        rid = next(self._ids)
        with self.lock:
            if not self.alive:
                raise RuntimeError(f"the {self.name} process is not running")
            self.pending[rid] = fut
        try:
            with self.send_lock:
                self.conn.send((rid, request))
        except (EOFError, OSError, ValueError):  # ValueError: closed meanwhile
            with self.lock:
                self.pending.pop(rid, None)
                self.alive = False
            raise RuntimeError(f"the {self.name} process exited") from None
        return fut

    def call(self, request: Any) -> Any:
        return self.submit(request).result()

    def load(self) -> int:
        """Calls in flight."""
        with self.lock:
            return len(self.pending)

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)  # the child's recv sees the end and it exits
        except OSError:
            pass
        if self.reader is not None and self.reader is not threading.current_thread():
            self.reader.join(5)
        for c in (self.conn, self.sock):
            try:
                c.close()
            except OSError:
                pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def serve_child(init: Callable[[Any], tuple[Any, Callable[[Any], Any]]]) -> None:
    """The child's main: ``init(setup)`` -> (info for the parent, handler of one request)."""
    import signal

    from sgalign_server.process_tuning import keep_freed_memory, settle_gc

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the process group: the server drains first
    keep_freed_memory()
    name = os.environ.get(CHILD_NAME_ENV, "child")
    logging.basicConfig(level=os.environ.get(CHILD_LOG_LEVEL_ENV, "WARNING"),
                        format=f"%(asctime)s %(levelname)s %(name)s [{name} process]: %(message)s")
    conn = Connection(int(sys.argv[1]))
    try:
        setup = conn.recv()
        info, handle = init(setup)
        settle_gc()  # after the model and the rest of the start-up: see process_tuning
        conn.send(("ready", info))
        log.info("%s process %d ready", name, os.getpid())
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        # a bad setting (a model file that is not one, say) is its message; anything else its traceback
        report = str(exc) if isinstance(exc, (ValueError, FileNotFoundError)) else traceback.format_exc()
        try:
            conn.send(("error", report))
        except OSError:
            pass
        return
    while True:
        try:
            rid, request = conn.recv()
        except (EOFError, OSError):  # the server closed the socket or exited
            return
        try:
            reply = (rid, True, handle(request))
        except Exception as e:  # noqa: BLE001 - sent back, raised in the caller
            reply = (rid, False, _picklable(e))
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception as e:  # noqa: BLE001 - a value that does not pickle
            conn.send((rid, False, RuntimeError(f"reply does not pickle: {type(e).__name__}: {e}")))


def _picklable(e: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(e).__name__}: {e}")
