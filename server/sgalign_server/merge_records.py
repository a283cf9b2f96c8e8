"""Merge records: what merging one fragment into its map decided, kept so a restart need not decide it again.

A map's merge state (:class:`~sgalign_server.matching.global_map.MapState`) is built by adding
its fragments one by one; each add verifies the new fragment against up to four stored ones
(registration, ICP, the verdict: about 50 ms for a 30-node fragment) and keeps the verified links.
Everything else of the state (poses, clusters, the fused graph) is computed from the fragments
and those links. A record holds, for one merged fragment, the links its add made and the place
of that add in the map's merge order, so replaying the records in that order rebuilds exactly
the state the server held, without a single verification:

* the same links, including after deletions (a link to a deleted fragment is dropped, as
  ``MapState.remove`` does), where merging the remaining fragments again could pick other
  candidates once a deleted one no longer competes for the four places;
* the same order: concurrent uploads to one map commit in one order and may merge in another
  (the map's lock is taken after the commit), and the first fragment merged anchors the frame.

A record is valid only for the code, model and merge settings that wrote it: its
:func:`fingerprint` (the record format, the encoder version, the merge configuration including
the learned verdict) must equal the server's, else it is ignored and the fragment merged (and
recorded) again. Records are a cache of decisions, not the truth: losing one (a crash between an
upload's commit and its record) only costs that fragment's verification at the next start.

Payload: UTF-8 JSON (floats as Python writes them, which read back bit for bit), no pickle.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sgalign_server.matching.global_map import MergeConfig, PairLink
from sgalign_server.matching.registration import Registration
from sgalign_server.matching.similarity import Match
from sgalign_server.matching.verify import Verification

log = logging.getLogger(__name__)

#: Bumped whenever the payload or what a link means changes: older records are then ignored.
RECORD_FORMAT = 1


@dataclass(frozen=True)
class MergeRecord:
    """One merged fragment's record: its place in the map's merge order (0, 1, 2, ... per map) and
    the links its add made (each verified from the fragment with the smaller order key)."""

    fragment_id: int
    order: int
    links: tuple[PairLink, ...]


def fingerprint(config: MergeConfig, model_version: str) -> str:
    """What a record's decisions depend on besides the fragments: the record format, the encoder
    version (the embeddings) and every merge setting (``repr`` of the frozen config: floats,
    tuples and strings only, the learned verdict's coefficients included). 32 hex digits."""
    text = f"format={RECORD_FORMAT};model={model_version};config={config!r}"
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def _float(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x  # JSON has no NaN (an alignment score without embeddings)


def _unfloat(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def _matches(ms: Sequence[Match]) -> list[list]:
    return [[int(m.source), int(m.reference), float(m.similarity), int(m.rank)] for m in ms]


def _unmatches(rows: list[list]) -> tuple[Match, ...]:
    return tuple(Match(int(s), int(r), float(sim), int(rank)) for s, r, sim, rank in rows)


def _verification(v: Verification) -> dict:
    reg = v.registration
    return {
        "candidates": _matches(v.candidates), "verified": _matches(v.verified),
        "registration": None if reg is None else {
            "T": np.asarray(reg.T, dtype=np.float64).reshape(-1).tolist(),
            "inliers": np.asarray(reg.inliers, dtype=np.int64).tolist(), "rmse": float(reg.rmse),
            "residuals": np.asarray(reg.residuals, dtype=np.float64).tolist(), "confidence": float(reg.confidence)},
        "alignment_score": _float(v.alignment_score), "evidence": float(v.evidence), "overlaps": bool(v.overlaps),
        "overlay": [int(v.overlay[0]), int(v.overlay[1])],
    }


def _unverification(d: dict) -> Verification:
    r = d["registration"]
    reg = None if r is None else Registration(
        np.asarray(r["T"], dtype=np.float64).reshape(4, 4), np.asarray(r["inliers"], dtype=np.int64), float(r["rmse"]),
        np.asarray(r["residuals"], dtype=np.float64), float(r["confidence"]))
    return Verification(_unmatches(d["candidates"]), _unmatches(d["verified"]), reg, _unfloat(d["alignment_score"]),
                        float(d["evidence"]), bool(d["overlaps"]), (int(d["overlay"][0]), int(d["overlay"][1])))


def encode_links(links: Sequence[PairLink]) -> bytes:
    """The payload of a record: its links as JSON bytes (fragment names are the store's ids)."""
    body = [{"source": lk.source, "reference": lk.reference, "verification": _verification(lk.verification)}
            for lk in links]
    return json.dumps({"format": RECORD_FORMAT, "links": body}, separators=(",", ":"), allow_nan=False).encode()


def decode_links(payload: bytes) -> tuple[PairLink, ...]:
    """:func:`encode_links` read back: equal links (matrices and floats bit for bit).

    Raises ValueError on a payload of another format (the fingerprint keeps those away)."""
    doc = json.loads(bytes(payload).decode())
    if doc.get("format") != RECORD_FORMAT:
        raise ValueError(f"merge record: format {doc.get('format')!r}, this code reads {RECORD_FORMAT}")
    return tuple(PairLink(str(x["source"]), str(x["reference"]), _unverification(x["verification"]))
                 for x in doc["links"])


class RecordBook:
    """A store's merge records under one fingerprint: ``store`` is anything with the store's
    ``merge_records``, ``put_merge_record`` and ``put_merge_records`` (sgalign_server/store/repository.py)."""

    def __init__(self, store, fingerprint: str):  # noqa: ANN001 - the store (duck-typed: no SQL here)
        self.store, self.fingerprint = store, fingerprint

    def load(self, map_id: str) -> list[MergeRecord]:
        """The map's valid records in merge order (a record that cannot be read is skipped:
        its fragment is then merged again)."""
        out = []
        for fragment_id, order, payload in self.store.merge_records(map_id, self.fingerprint):
            try:
                out.append(MergeRecord(fragment_id, order, decode_links(payload)))
            except (ValueError, KeyError, TypeError):
                continue
        return out

    def save_payload(self, fragment_id: int, order: int, payload: bytes) -> bool:
        """Write (or replace) a record, ``payload`` from :func:`encode_links`; False when the
        fragment is no longer stored."""
        return bool(self.store.put_merge_record(int(fragment_id), int(order), self.fingerprint, payload))

    def save_first(self, records: Sequence[tuple[int, int, bytes]]) -> list[bool]:
        """Write (fragment id, order, payload) records in one transaction, each unless its fragment
        is gone or already has a record under this fingerprint (the first merge recorded wins)."""
        return self.store.put_merge_records(list(records), self.fingerprint, replace=False)


class RecordWriter:
    """Writes the records of uploads' merges from a background thread, batched into one
    transaction per turn, so an upload hands its record over and answers without waiting for
    the store's writer (a write on the upload's path cost 10 % of the throughput at 16 clients,
    docs/BENCHMARKS.md, Restart). A record still queued when the process dies is lost, which costs
    only its fragment's verification at the next start. :meth:`close` writes what is queued."""

    def __init__(self, book: RecordBook, max_batch: int = 256):
        self.book, self.max_batch = book, max_batch
        self._queue: list[tuple[int, int, bytes]] = []
        self._busy = False
        self._closed = False
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None

    def put(self, fragment_id: int, order: int, payload: bytes) -> bool:
        """Queue a record; False (and dropped) once the writer is closed: an upload still running
        when the server stops loses only its record, never its reply."""
        with self._cv:
            if self._closed:
                log.info("merge record of fragment %s not written: the server is stopping", fragment_id)
                return False
            self._queue.append((int(fragment_id), int(order), bytes(payload)))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="merge-records", daemon=True)
                self._thread.start()
            self._cv.notify_all()
        return True

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if not self._queue:
                    return
                batch, self._queue = self._queue[:self.max_batch], self._queue[self.max_batch:]
                self._busy = True
            try:
                self.book.save_first(batch)
            except Exception:  # noqa: BLE001 - a record is a cache: logged, never raised into an upload
                log.warning("could not write %d merge record(s)", len(batch), exc_info=True)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every record put so far is written (or failed); False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._busy, timeout)

    def close(self, timeout: float = 30.0) -> None:
        """Write what is queued, then stop the thread."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
            thread = self._thread
        if thread is not None:
            thread.join(timeout)
