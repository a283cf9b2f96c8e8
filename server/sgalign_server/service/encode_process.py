"""The encoder in child processes, so that encoding runs on another core than the merge.

An upload's CPU is mostly Python (the encoder's featurization and farthest point sampling, the
merge's verifications): threads of one process share one GIL, so before this the encode of one
upload and the merge of another took turns on one core of two. :class:`ProcessEncoder`
implements :class:`~sgalign_server.encoding.FragmentEncoder` by sending each fragment (its
protobuf bytes) to one of ``processes`` child processes that load the model themselves
(each a fresh interpreter: no gRPC or lock state is forked) and reply with the embeddings.

Micro-batching (one ``encode_many`` call over the uploads waiting in a child's socket) was tried
and is not done: a child encodes one fragment at a time, as in process. One call over several
uploads embeds all their new strings in one text-encoder pass, and in bf16 that changes those embeddings by up to 5e-4
(packed batches of another size), so an upload's vectors would depend on what arrived with it;
with a warm text cache the only shared work left is the forward pass of each fragment, which is
per fragment anyway. The child is not the bottleneck (the merge in the server process is).

A child that dies fails the calls it held (RuntimeError) and is started again on the next call.
"""

from __future__ import annotations

import itertools
import logging
import os
import socket
import subprocess
import sys
import threading
import traceback
from concurrent.futures import Future
from multiprocessing.connection import Connection
from typing import Sequence

import numpy as np

from sgalign_client.fragment import Fragment, Limits

log = logging.getLogger(__name__)

#: The child decodes fragments the server has already validated (or built in process): no size limit.
_UNLIMITED = Limits(max_nodes=1 << 40, max_edges=1 << 40, max_points=1 << 40, max_vertices=1 << 40,
                    max_faces=1 << 40, max_string=1 << 40, max_referrals=1 << 40, max_attributes=1 << 40)


def _child_main(conn, spec: str, torch_threads: int) -> None:  # noqa: ANN001 - a multiprocessing Connection
    """The child: load the model, say who it is, then encode what arrives until the socket closes
    (the server's stop, or its exit of any kind)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the process group: the server drains first
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")
        from sgalign_server.service.app import load_model

        encoder = load_model(spec)
        if hasattr(encoder, "model"):  # torch is loaded: one intra-op thread, as the server's
            import torch

            torch.set_num_threads(max(1, int(torch_threads)))
        from sgalign.v1 import fragment_pb2
        from sgalign_client.convert import fragment_from_proto

        conn.send(("ready", {"name": encoder.name, "version": encoder.version, "dim": int(encoder.dim),
                             "meta": dict(getattr(encoder, "meta", None) or {}),
                             "overlap_threshold": getattr(encoder, "overlap_threshold", None)}))
    except BaseException:  # noqa: BLE001 - reported to the parent
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            rid, data = conn.recv()
        except (EOFError, OSError):  # the server closed the socket or exited
            return
        try:
            f = fragment_from_proto(fragment_pb2.Fragment.FromString(data), _UNLIMITED)
            reply = (rid, True, np.asarray(encoder.encode(f), dtype=np.float32))
        except Exception as e:  # noqa: BLE001 - sent back, raised in the caller
            reply = (rid, False, _picklable(e))
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return


def _picklable(e: BaseException) -> BaseException:
    import pickle

    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(e).__name__}: {e}")


class _Child:
    """One child process, its socket, and the calls it has not answered yet."""

    def __init__(self, spec: str, torch_threads: int, timeout_s: float):
        # A fresh interpreter (python -m this module), not multiprocessing's spawn: that re-runs
        # the parent's __main__ script, and a server started from a script without a main guard
        # would start again in the child.
        ours, theirs = socket.socketpair()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", __name__, str(theirs.fileno()), spec, str(int(torch_threads))],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        self.sock = ours  # kept for shutdown(), which also wakes the reader thread's recv
        self.conn = Connection(os.dup(ours.fileno()))
        self.pending: dict[int, Future] = {}
        # Two locks: ``lock`` guards ``pending`` and ``alive`` and is never held across I/O;
        # ``send_lock`` orders whole messages. A send blocks while the child's socket buffer is full,
        # and the child drains it only after its replies are read: the reader must not wait on it.
        self.lock = threading.Lock()
        self.send_lock = threading.Lock()
        self.alive = False
        self.reader: threading.Thread | None = None
        if not self.conn.poll(timeout_s):
            self.close()
            raise RuntimeError(f"the encoder process did not start within {timeout_s:.0f} s")
        try:
            kind, info = self.conn.recv()
        except (EOFError, OSError):
            self.close()
            raise RuntimeError("the encoder process exited while loading the model") from None
        if kind != "ready":
            self.close()
            raise RuntimeError(f"the encoder process could not load the model:\n{info}")
        self.info = info
        self.alive = True
        self.reader = threading.Thread(target=self._read, name="encoder-reply", daemon=True)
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
            fut.set_exception(RuntimeError("the encoder process exited before replying"))

    def submit(self, rid: int, data: bytes) -> Future:
        fut: Future = Future()
        with self.lock:
            if not self.alive:
                raise RuntimeError("the encoder process is not running")
            self.pending[rid] = fut
        try:
            with self.send_lock:
                self.conn.send((rid, data))
        except (EOFError, OSError, ValueError):  # ValueError: closed meanwhile
            with self.lock:
                self.pending.pop(rid, None)
                self.alive = False
            raise RuntimeError("the encoder process exited") from None
        return fut

    def load(self) -> int:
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
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


class ProcessEncoder:
    """A :class:`~sgalign_server.encoding.FragmentEncoder` whose model runs in ``processes`` child
    processes (``spec`` as for :func:`sgalign_server.service.app.load_model`). Thread-safe; each
    call goes to the child with the fewest calls in flight. ``close()`` stops the children."""

    out_of_process = True  # Maps: encoding costs this process no CPU worth rationing

    def __init__(self, spec: str, processes: int = 1, *, torch_threads: int = 1, start_timeout_s: float = 600.0):
        if processes < 1:
            raise ValueError(f"processes: must be >= 1, got {processes}")
        self.spec, self.torch_threads, self.start_timeout_s = spec, torch_threads, start_timeout_s
        self._ids = itertools.count()
        self._lock = threading.Lock()  # guards _children (restarts)
        self._closed = False
        self._children: list[_Child] = [None] * processes  # type: ignore[list-item]
        starters = [threading.Thread(target=self._start, args=(i,)) for i in range(processes)]
        for t in starters:
            t.start()
        for t in starters:
            t.join()
        if any(c is None for c in self._children):
            self.close()
            raise self._start_error  # type: ignore[misc]
        info = self._children[0].info
        self.name, self.version, self.dim = info["name"], info["version"], int(info["dim"])
        self.meta = info["meta"]
        self.overlap_threshold = info["overlap_threshold"]
        log.info("encoder %s version %s in %d process(es) (pid %s)", self.name, self.version, processes,
                 ", ".join(str(c.proc.pid) for c in self._children))

    def _start(self, i: int) -> None:
        try:
            self._children[i] = _Child(self.spec, self.torch_threads, self.start_timeout_s)
        except BaseException as e:  # noqa: BLE001 - re-raised by the caller
            self._start_error = e

    @property
    def pids(self) -> list[int]:
        return [c.proc.pid for c in self._children if c is not None]

    def _child(self) -> _Child:
        with self._lock:
            if self._closed:
                raise RuntimeError("the encoder is closed")
            for i, c in enumerate(self._children):
                if not c.alive:  # died: start it again (the model loads in the new child)
                    log.warning("encoder process %d exited; starting it again", c.proc.pid)
                    c.close()
                    self._children[i] = _Child(self.spec, self.torch_threads, self.start_timeout_s)
                    if self._children[i].info["version"] != self.version:
                        raise RuntimeError("the restarted encoder process has another model version")
            return min(self._children, key=_Child.load)

    def submit(self, fragment: Fragment, data: bytes | None = None) -> Future:
        """Start encoding ``fragment`` (``data``: its serialized protobuf, if the caller has it)."""
        if data is None:
            from sgalign_client.convert import fragment_to_proto

            data = fragment_to_proto(fragment).SerializeToString()
        return self._child().submit(next(self._ids), data)

    def encode(self, fragment: Fragment) -> np.ndarray:
        """float32 (N, dim), L2-normalised, row i for ``fragment.nodes[i]``."""
        return self.submit(fragment).result()

    def encode_many(self, fragments: Sequence[Fragment]) -> list[np.ndarray]:
        futures = [self.submit(f) for f in fragments]
        return [f.result() for f in futures]

    def close(self) -> None:
        with self._lock:
            self._closed = True
            children, self._children = [c for c in self._children if c is not None], []
        for c in children:
            c.close()


def encode_processes_default() -> int:
    """One encoder process where there are at least two CPUs (else encoding stays in process)."""
    return 1 if (os.cpu_count() or 1) >= 2 else 0


if __name__ == "__main__":  # the child: python -m sgalign_server.service.encode_process FD SPEC TORCH_THREADS
    _child_main(Connection(int(sys.argv[1])), sys.argv[2], int(sys.argv[3]))
