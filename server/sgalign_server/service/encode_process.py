"""The encoder in child processes, so that encoding runs on another core than the merge.

An upload's CPU is mostly Python (the encoder's featurization and farthest point sampling, the
merge's verifications): threads of one process share one GIL, so before this the encode of one
upload and the merge of another took turns on one core of two. :class:`ProcessEncoder`
implements :class:`~sgalign_server.encoding.FragmentEncoder` by sending each fragment (its
``maps.packed``) to one of ``processes`` child processes that load the model themselves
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

import logging
import threading
from concurrent.futures import Future
from typing import Sequence

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_server.service.child import Child, serve_child

log = logging.getLogger(__name__)


def _init(setup: dict):  # noqa: ANN202 - the child's side (service/child.py)
    """Load the model; requests are fragments as ``maps.packed`` makes them, replies float32 (N, dim)."""
    from sgalign_server.process_tuning import one_blas_thread

    one_blas_thread()
    from sgalign_server.service.app import load_model

    encoder = load_model(setup["spec"])
    if hasattr(encoder, "model"):  # torch is loaded: its intra-op threads as the server's
        import torch

        torch.set_num_threads(max(1, int(setup["torch_threads"])))
    warm_up = getattr(encoder, "warm_up", None)
    if callable(warm_up):  # before the child reports ready: the first upload finds it done
        warm_up()
    from sgalign_server.maps import unpacked

    info = {"name": encoder.name, "version": encoder.version, "dim": int(encoder.dim),
            "meta": dict(getattr(encoder, "meta", None) or {}),
            "overlap_threshold": getattr(encoder, "overlap_threshold", None)}

    def handle(data: bytes) -> np.ndarray:
        return np.asarray(encoder.encode(unpacked(data)), dtype=np.float32)

    return info, handle


class ProcessEncoder:
    """A :class:`~sgalign_server.encoding.FragmentEncoder` whose model runs in ``processes`` child
    processes (``spec`` as for :func:`sgalign_server.service.app.load_model`). Thread-safe; each
    call goes to the child with the fewest calls in flight. ``close()`` stops the children."""

    out_of_process = True  # Maps: encoding costs this process no CPU worth rationing

    def __init__(self, spec: str, processes: int = 1, *, torch_threads: int = 1, start_timeout_s: float = 600.0):
        if processes < 1:
            raise ValueError(f"processes: must be >= 1, got {processes}")
        self._setup = {"spec": spec, "torch_threads": int(torch_threads)}
        self.start_timeout_s = start_timeout_s
        self._lock = threading.Lock()  # guards _children (restarts)
        self._closed = False
        self._children: list[Child | None] = [None] * processes
        errors: list[BaseException] = []

        def start(i: int) -> None:
            try:
                self._children[i] = self._new_child()
            except BaseException as e:  # noqa: BLE001 - re-raised below
                errors.append(e)

        starters = [threading.Thread(target=start, args=(i,)) for i in range(processes)]
        for t in starters:
            t.start()
        for t in starters:
            t.join()
        if errors:
            self.close()
            raise errors[0]
        info = self._children[0].info  # type: ignore[union-attr]
        self.name, self.version, self.dim = info["name"], info["version"], int(info["dim"])
        self.meta = info["meta"]
        self.overlap_threshold = info["overlap_threshold"]
        log.info("encoder %s version %s in %d process(es) (pid %s)", self.name, self.version, processes,
                 ", ".join(str(p) for p in self.pids))

    def _new_child(self) -> Child:
        return Child(__name__, self._setup, self.start_timeout_s, name="encoder")

    @property
    def pids(self) -> list[int]:
        return [c.proc.pid for c in self._children if c is not None]

    def _child(self) -> Child:
        with self._lock:
            if self._closed:
                raise RuntimeError("the encoder is closed")
            for i, c in enumerate(self._children):
                if not c.alive:  # died: start it again (the model loads in the new child)
                    log.warning("encoder process %d exited; starting it again", c.proc.pid)
                    c.close()
                    self._children[i] = new = self._new_child()
                    if new.info["version"] != self.version:
                        raise RuntimeError("the restarted encoder process has another model version")
            return min(self._children, key=Child.load)  # type: ignore[arg-type]

    def submit(self, fragment: Fragment, data: bytes | None = None) -> Future:
        """Start encoding ``fragment`` (``data``: it ``maps.packed``, if the caller has it)."""
        if data is None:
            from sgalign_server.maps import packed

            data = packed(fragment)
        return self._child().submit(data)

    def encode(self, fragment: Fragment, data: bytes | None = None) -> np.ndarray:
        """float32 (N, dim), L2-normalised, row i for ``fragment.nodes[i]`` (``data``: as for :meth:`submit`)."""
        return self.submit(fragment, data).result()

    def encode_many(self, fragments: Sequence[Fragment]) -> list[np.ndarray]:
        futures = [self.submit(f) for f in fragments]
        return [f.result() for f in futures]

    def close(self) -> None:
        with self._lock:
            self._closed = True
            children, self._children = [c for c in self._children if c is not None], []
        for c in children:
            c.close()


if __name__ == "__main__":  # a child: python -m sgalign_server.service.encode_process FD
    serve_child(_init)
