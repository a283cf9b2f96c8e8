"""The map merge in a child process: :class:`ProcessMerger` has :class:`~sgalign_server.map_merge.MapMerger`'s
interface and runs one in a helper process (service/child.py) that reads the store itself.

Why: the merge (verifying an upload against up to 4 stored fragments, the pose graph) is about
half of an upload's CPU, pure Python and numpy, serial per map. In the server process it shares
one GIL with every other upload's decoding, store transaction and overlap summary, so those took
turns with it on one core, and every small numpy call of the merge handed the GIL to another
request thread (16 uploads in flight: the merge's wall time 42 -> 75 ms, docs/BENCHMARKS.md,
Upload). In its own process it runs on the other core, on one thread, at its sequential speed.

What crosses the socket: for ``add`` the stored record, the fragment as ``maps.packed`` makes it
(one packing for both children) and its embeddings, or only its id (a replay: the child reads the
committed fragment from the store, bit-identical: store/codec.py); back the
:class:`~sgalign_server.map_merge.Merged` (pose and verifications, without candidate lists). The child's merge
state is built from the store as the in-process one is (map_merge.py: merge records replayed;
an upload's record goes back in its Merged for the server to write, a build's records are written
here); a child that dies is started again on the next call and rebuilds its maps from the store.
Per-map serialisation stays with the caller (Maps holds the map's lock around ``add``) and the
child handles one request at a time.
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import Future
from typing import TYPE_CHECKING, Iterator, Sequence

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_server.map_merge import MapMerger, Merged
from sgalign_server.service.child import Child, serve_child

if TYPE_CHECKING:
    from sgalign_server.map_values import FragmentPose, GraphPage
    from sgalign_server.matching.global_map import MergeConfig
    from sgalign_server.store.repository import StoredFragment

log = logging.getLogger(__name__)


def _init(setup: dict):  # noqa: ANN202 - the child's side (service/child.py)
    from sgalign_server.process_tuning import one_blas_thread

    one_blas_thread()
    from sgalign_server.model.lru import LRU
    from sgalign_server.store.repository import Store

    store = Store.open(setup["db_url"], create=False, group_commit=False)
    version = setup["model_version"]
    cache = LRU(int(setup["cache_fragments"]))  # fragment id -> (stored, fragment, vectors)

    def load(fragment_id: int):  # noqa: ANN202 - as Maps._load: (stored, fragment, float32 (N, D))
        hit = cache.get(fragment_id)
        if hit is None:
            hit = store.fragment_with_embeddings(fragment_id, version)
            cache.put(fragment_id, hit)
        return hit

    from sgalign_server.maps import unpacked
    from sgalign_server.merge_records import RecordBook, fingerprint

    records = RecordBook(store, fingerprint(setup["config"], version))
    # An upload's record goes back in its Merged and the server writes it: a write here would
    # queue on SQLite's lock behind the server's group commits (busy-handler sleeps in this, the
    # serial stage). Records of a map being built are written here.
    merger = MapMerger(load, lambda map_id: store.list_fragments(map_id=map_id), setup["config"],
                       records=records, defer_records=True)

    def handle(request: tuple):  # noqa: ANN202
        method, args = request
        if method == "add":  # (ranked, fragment id) or (ranked, stored, packed fragment, vectors): ProcessMerger.add
            ranked, *args = args
            if len(args) == 1:
                stored, fragment, vectors = load(int(args[0]))
            else:
                stored, data, vectors = args
                fragment = unpacked(data)
                cache.put(int(stored.fragment_id), (stored, fragment, vectors))
            return merger.add(stored, fragment, vectors, ranked=int(ranked))
        if method == "remove":
            for fid in args:
                cache.pop(int(fid))
            return merger.remove(args)
        if method == "pose":
            return merger.pose(load(int(args))[0])
        if method == "graph_pages":
            return list(merger.graph_pages(*args))
        if method == "forget_stale":
            return merger.forget_stale(args)
        if method == "warm":
            return merger.warm(args)
        if method == "loaded_maps":
            return merger.loaded_maps()
        if method == "replayed":
            return merger.replayed(args)
        raise ValueError(f"unknown merge request {method!r}")

    return {"pid": __import__("os").getpid()}, handle


class ProcessMerger:
    """:class:`MapMerger`'s interface, the state in a child process on the same database."""

    out_of_process = True  # Maps: a merge costs this process no CPU worth rationing

    def __init__(self, db_url: str, model_version: str, config: "MergeConfig", cache_fragments: int = 4096,
                 start_timeout_s: float = 120.0):
        self.config = config
        self._setup = {"db_url": db_url, "model_version": model_version, "config": config,
                       "cache_fragments": int(cache_fragments)}
        self.start_timeout_s = start_timeout_s
        self._lock = threading.Lock()  # guards _child (restarts)
        self._closed = False
        self._child: Child | None = self._new_child()
        log.info("map merge in process %d", self._child.proc.pid)

    def _new_child(self) -> Child:
        return Child(__name__, self._setup, self.start_timeout_s, name="merge")

    @property
    def pid(self) -> int:
        return self._child.proc.pid if self._child is not None else 0

    def _call(self, method: str, args: object):  # noqa: ANN202
        return self._submit(method, args).result()

    def _submit(self, method: str, args: object) -> Future:
        with self._lock:
            if self._closed or self._child is None:
                raise RuntimeError("the merger is closed")
            if not self._child.alive:  # died: a new one rebuilds the maps from the store on use
                log.warning("merge process %d exited; starting it again", self._child.proc.pid)
                self._child.close()
                self._child = self._new_child()
            child = self._child
        return child.submit((method, args))

    # -- MapMerger's interface ----------------------------------------------------------------
    def add(self, stored: "StoredFragment", fragment: Fragment, vectors: np.ndarray, ranked: int = 0, *,
            serialized: bytes | None = None) -> Merged:
        """Merge a committed fragment. With ``serialized`` (the fragment ``maps.packed``, which
        the upload has made for the encoder too) the child unpacks it and takes ``vectors``;
        without, it reads both from the store. Either way the values the store holds (lossless,
        store/codec.py). The verifications in the reply carry no candidate lists."""
        return self.submit_add(stored, fragment, vectors, ranked, serialized=serialized).result()

    def submit_add(self, stored: "StoredFragment", fragment: Fragment, vectors: np.ndarray, ranked: int = 0, *,
                   serialized: bytes | None = None) -> Future:
        """:meth:`add` started: a Future of its :class:`Merged` (the caller holds the map's lock
        until it is done)."""
        if serialized is None:
            return self._submit("add", (int(ranked), int(stored.fragment_id)))
        return self._submit("add", (int(ranked), stored, serialized, np.ascontiguousarray(vectors, dtype=np.float32)))

    def remove(self, fragment_ids: Sequence[int]) -> None:
        self._call("remove", [int(f) for f in fragment_ids])

    def pose(self, stored: "StoredFragment") -> "FragmentPose":
        return self._call("pose", int(stored.fragment_id))

    def graph_pages(self, map_id: str, page_size: int, include_points: bool = False) -> Iterator["GraphPage"]:
        return iter(self._call("graph_pages", (map_id, int(page_size), bool(include_points))))

    def forget_stale(self, changes: Sequence[tuple[str, str, int]]) -> list[str]:
        # Called under the map's lock by every upload (index/follower.py), mostly with nothing
        # foreign: no round trip then, which would wait behind the merges queued in the child.
        if not changes:
            return []
        return self._call("forget_stale", [(str(k), str(m), int(f)) for k, m, f in changes])

    def warm(self, map_ids: Sequence[str]) -> list[str]:
        """:meth:`MapMerger.warm` in the child (one request: uploads queue behind it)."""
        return self._call("warm", [str(m) for m in map_ids])

    def loaded_maps(self) -> list[str]:
        """Maps whose merge state the child holds."""
        return self._call("loaded_maps", None)

    def replayed(self, map_id: str) -> int | None:
        """:meth:`MapMerger.replayed` in the child."""
        return self._call("replayed", str(map_id))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            child, self._child = self._child, None
        if child is not None:
            child.close()


if __name__ == "__main__":  # a child: python -m sgalign_server.merge_process FD
    serve_child(_init)
