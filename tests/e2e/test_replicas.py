"""Two `sgalign-server serve` processes on one PostgreSQL: a fragment uploaded through one is
matched through the other within 1 s (the index follower polls the store's sequence), deletes
propagate too, and the per-map lock (store/locks.py) excludes across database sessions."""

from __future__ import annotations

import threading
import time

import pytest

from sgalign_client.client import MapClient
from sgalign_server.serve_process import ServeProcess, wait_until
from sgalign_server.store.testing import postgres_unreachable_reason, temporary_postgres_database
from sgalign_server.workload import synthetic_fragment

CATCH_UP_LIMIT_S = 1.0


@pytest.fixture
def pg_url():  # noqa: ANN201
    reason = postgres_unreachable_reason()
    if reason:
        pytest.skip(reason)
    with temporary_postgres_database(prefix="sgalign_replicas") as url:
        yield url


def _matched_fragments(client: MapClient, fragment, fragment_id: str) -> bool:  # noqa: ANN001
    reply = client.match(fragment, map_id=fragment.map_id, fragment_ids=[fragment_id], top_k=1)
    return any(m.fragment_id == fragment_id for row in reply.nodes for m in row.matches)


@pytest.mark.timeout(90)
def test_upload_through_one_replica_is_matched_through_the_other(tmp_path, pg_url) -> None:
    with ServeProcess(tmp_path / "a", pg_url) as a, ServeProcess(tmp_path / "b", pg_url) as b, \
            MapClient(a.target, timeout=10) as ca, MapClient(b.target, timeout=10) as cb:
        latencies = []
        for i in range(8):
            frag = synthetic_fragment(i, map_id="shared", session=f"robot{i % 2}", key=f"k{i}")
            writer, reader = (ca, cb) if i % 2 == 0 else (cb, ca)
            fid = writer.upload(frag).fragment.fragment_id
            latencies.append(wait_until(lambda: _matched_fragments(reader, frag, fid), timeout_s=5))  # noqa: B023
        print(f"replica catch-up: max {max(latencies) * 1000:.0f} ms, "
              f"mean {sum(latencies) / len(latencies) * 1000:.0f} ms over {len(latencies)} uploads")
        assert max(latencies) <= CATCH_UP_LIMIT_S, latencies
        # both replicas list the same fragments; a delete through one disappears from the other
        assert [f.fragment_id for f in ca.list_fragments()] == [f.fragment_id for f in cb.list_fragments()]
        frag0 = synthetic_fragment(0, map_id="shared", session="robot0", key="k0")
        fid0 = ca.list_fragments(map_id="shared")[0].fragment_id
        ca.delete_fragment(fid0)
        wait_until(lambda: not _matched_fragments(cb, frag0, fid0), timeout_s=CATCH_UP_LIMIT_S)
        # the same key uploaded through both replicas names one fragment
        again = synthetic_fragment(0, map_id="shared", session="robot0", key="k-race")
        ids = {ca.upload(again).fragment.fragment_id, cb.upload(again).fragment.fragment_id}
        assert len(ids) == 1


@pytest.mark.timeout(60)
def test_map_lock_excludes_across_database_sessions(pg_url) -> None:
    from sgalign_server.store.locks import map_lock
    from sgalign_server.store.repository import Store

    stores = [Store.open(pg_url), Store.open(pg_url)]  # two engines: two processes' connections
    inside, overlaps, order = [0], [0], []
    guard = threading.Lock()

    def critical(store: Store, name: str) -> None:
        for _ in range(5):
            with map_lock(store, "lab"):
                with guard:
                    inside[0] += 1
                    overlaps[0] += inside[0] > 1
                order.append(name)
                time.sleep(0.01)
                with guard:
                    inside[0] -= 1

    threads = [threading.Thread(target=critical, args=(s, n)) for s, n in zip(stores, "ab")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    try:
        assert overlaps[0] == 0 and sorted(order) == ["a"] * 5 + ["b"] * 5
        with map_lock(stores[0], "lab"):  # another map is not blocked; the same map times out
            with map_lock(stores[1], "hall", timeout_s=2):
                pass
            with pytest.raises(TimeoutError, match="lab"):
                with map_lock(stores[1], "lab", timeout_s=0.3):
                    pass
    finally:
        for s in stores:
            s.close()


def test_a_lock_timeout_does_not_stay_on_the_pooled_connection(pg_url) -> None:
    from sqlalchemy import text

    from sgalign_server.store.locks import map_lock
    from sgalign_server.store.repository import Store

    store = Store.open(pg_url)
    try:
        store.engine.dispose()  # the lock's connection is the only one in the pool afterwards
        with map_lock(store, "lab", timeout_s=0.2):
            pass
        with store.engine.connect() as conn:  # a later transaction on it waits as long as it must
            assert conn.execute(text("SHOW lock_timeout")).scalar() == "0"
    finally:
        store.close()

def test_map_lock_on_sqlite_is_process_local(tmp_path) -> None:
    from sgalign_server.store.locks import map_lock, map_lock_key
    from sgalign_server.store.repository import Store

    store = Store.open(Store.sqlite_url(tmp_path))
    try:
        with map_lock(store, "lab"):
            with pytest.raises(TimeoutError):
                with map_lock(store, "lab", timeout_s=0.05):
                    pass
        with map_lock(store, "lab", timeout_s=0.05):
            pass
        assert map_lock_key("lab") == map_lock_key("lab") != map_lock_key("hall")
    finally:
        store.close()
