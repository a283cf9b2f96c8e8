"""Merge records: a map's merge state rebuilt from the store replays what each merge decided,
on a real SQLite file and the real PostgreSQL (the ``store`` fixture), with the real encoder
interface (the non-learned baseline) and the real merge."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from sqlalchemy import text

from sgalign_server.data.scenarios import cut_scenario
from sgalign_server.data.synthetic import generate_scene
from sgalign_server.map_merge import MapMerger
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.global_map import MapState, MergeConfig
from sgalign_server.merge_records import RecordBook, decode_links, encode_links, fingerprint

ENCODER = BaselineEncoder()


def _fragments(n: int = 5, seed: int = 3):  # noqa: ANN202
    sc = cut_scenario(generate_scene(seed, n_objects=(24, 28)), n, np.random.default_rng(seed))
    return [f.replace(map_id="lab", session=f"robot{i}") for i, f in enumerate(sc.fragments)]


def _merger(store, config: MergeConfig = MergeConfig(), fp: str | None = None) -> MapMerger:  # noqa: ANN001
    fp = fp if fp is not None else fingerprint(config, ENCODER.version)
    return MapMerger(lambda fid: store.fragment_with_embeddings(fid, ENCODER.version),
                     lambda map_id: store.list_fragments(map_id=map_id), config, records=RecordBook(store, fp))


def _stored_and_merged(store, n: int, seed: int) -> tuple:  # noqa: ANN001
    """``n`` fragments of one scan committed, then merged in commit order by a recording merger."""
    frags = _fragments(n, seed=seed)
    stored = [store.add_fragment(f, ENCODER.encode(f), ENCODER.version, f"h{i}") for i, f in enumerate(frags)]
    live = _merger(store)
    for s, f in zip(stored, frags):
        live.add(s, f, ENCODER.encode(f))
    return frags, stored, live


def _observed(merger: MapMerger) -> tuple:
    """Poses (bit for bit) and clusters (store node ids) of the map, as comparable values."""
    pages = list(merger.graph_pages("lab", 10_000))
    poses = tuple((p.fragment_id, p.component, p.in_map_frame, p.transform.tobytes()) for p in pages[0].poses)
    clusters = tuple(sorted(tuple(m.node_id for m in n.members) for n in pages[0].nodes))
    return poses, clusters


def test_links_round_trip_bit_for_bit() -> None:
    frags = _fragments()
    state = MapState()
    links = []
    for i, f in enumerate(frags):
        links += state.add(str(i), f, ENCODER.encode(f)).checked  # refused verifications too
    assert any(lk.verification.overlaps for lk in links) and any(not lk.verification.overlaps for lk in links)
    back = decode_links(encode_links(links))
    assert len(back) == len(links)
    for a, b in zip(links, back):
        assert (a.source, a.reference) == (b.source, b.reference)
        va, vb = a.verification, b.verification
        assert dataclasses.replace(va, registration=None) == dataclasses.replace(vb, registration=None) or (
            np.isnan(va.alignment_score) and np.isnan(vb.alignment_score))
        assert (va.registration is None) == (vb.registration is None)
        if va.registration is not None:
            for field in ("T", "inliers", "residuals"):
                x, y = getattr(va.registration, field), getattr(vb.registration, field)
                assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
            assert (va.registration.rmse, va.registration.confidence) == (vb.registration.rmse, vb.registration.confidence)


def test_fingerprint_follows_the_model_and_every_merge_setting() -> None:
    base = MergeConfig()
    fp = fingerprint(base, "v1")
    assert fp == fingerprint(MergeConfig(), "v1")
    assert fp != fingerprint(base, "v2")
    assert fp != fingerprint(dataclasses.replace(base, max_candidates=3), "v1")
    assert fp != fingerprint(dataclasses.replace(base, verify=dataclasses.replace(base.verify, min_verified=4)), "v1")


def test_a_rebuilt_map_replays_its_merges_in_merge_order_after_a_deletion(store) -> None:  # noqa: ANN001
    frags = _fragments()
    stored = [store.add_fragment(f, ENCODER.encode(f), ENCODER.version, f"h{i}") for i, f in enumerate(frags)]
    live = _merger(store)
    for i in (2, 0, 4, 1, 3):  # merged in another order than committed (concurrent uploads)
        live.add(stored[i], frags[i], ENCODER.encode(frags[i]))
    store.delete_fragment(stored[1].fragment_id)
    live.remove([stored[1].fragment_id])
    expected = _observed(live)
    assert expected[1] and any(len(c) > 1 for c in expected[1])  # the map does link fragments

    rebuilt = _merger(store)
    assert rebuilt.warm(["lab"]) == ["lab"]
    assert rebuilt.replayed("lab") == 4  # every remaining fragment from its record: nothing verified
    assert _observed(rebuilt) == expected
    # the anchor is the first fragment merged (stored[2]), not the first committed
    assert next(p for p in next(rebuilt.graph_pages("lab", 10)).poses if p.fragment_id == str(stored[2].fragment_id)
                ).transform.tobytes() == np.eye(4).tobytes()

    # a later merge continues the merge order where the records end
    extra = frags[1].replace(session="robot9")
    s_extra = store.add_fragment(extra, ENCODER.encode(extra), ENCODER.version, "h9")
    rebuilt.add(s_extra, extra, ENCODER.encode(extra))
    orders = [o for _, o, _ in store.merge_records("lab", fingerprint(MergeConfig(), ENCODER.version))]
    assert orders == sorted(orders) and orders[-1] == 5 and len(orders) == 5
    again = _merger(store)
    again.warm(["lab"])
    assert again.replayed("lab") == 5 and _observed(again) == _observed(rebuilt)


def test_records_of_another_configuration_are_ignored_and_rewritten(store) -> None:  # noqa: ANN001
    frags, stored, live = _stored_and_merged(store, 4, 5)
    other = dataclasses.replace(MergeConfig(), max_candidates=3)
    rebuilt = _merger(store, other)
    rebuilt.warm(["lab"])
    assert rebuilt.replayed("lab") == 0  # merged again under the new settings...
    assert len(store.merge_records("lab", fingerprint(other, ENCODER.version))) == 4  # ...and recorded
    assert len(store.merge_records("lab", fingerprint(MergeConfig(), ENCODER.version))) == 0  # replaced


def test_a_fragment_whose_record_was_lost_is_merged_again(store) -> None:  # noqa: ANN001
    frags, stored, live = _stored_and_merged(store, 4, 7)
    expected = _observed(live)
    with store.engine.begin() as conn:  # as if the process died between the commit and the record
        conn.execute(text("DELETE FROM merge_records WHERE fragment_id = :f"), {"f": stored[-1].fragment_id})
    rebuilt = _merger(store)
    rebuilt.warm(["lab"])
    assert rebuilt.replayed("lab") == 3
    assert _observed(rebuilt) == expected  # the last one merged last again: the same decisions
    assert len(store.merge_records("lab", fingerprint(MergeConfig(), ENCODER.version))) == 4


@pytest.mark.parametrize("payload", [b"not json", b'{"format": 999, "links": []}'])
def test_an_unreadable_record_is_skipped_and_its_fragment_merged(store, payload) -> None:  # noqa: ANN001
    frags, stored, live = _stored_and_merged(store, 3, 9)
    fp = fingerprint(MergeConfig(), ENCODER.version)
    store.put_merge_record(stored[0].fragment_id, 0, fp, payload)
    rebuilt = _merger(store)
    rebuilt.warm(["lab"])
    assert rebuilt.replayed("lab") == 2
    assert sorted(p.fragment_id for p in next(rebuilt.graph_pages("lab", 10)).poses) == sorted(
        str(s.fragment_id) for s in stored)


def test_the_background_writer_batches_keeps_the_first_record_and_writes_all_on_close(store) -> None:  # noqa: ANN001
    from sgalign_server.merge_records import RecordWriter

    frags = _fragments(3, seed=11)
    stored = [store.add_fragment(f, ENCODER.encode(f), ENCODER.version, f"h{i}") for i, f in enumerate(frags)]
    book = RecordBook(store, "fp")
    writer = RecordWriter(book, max_batch=2)
    writer.put(stored[0].fragment_id, 0, b"a")
    writer.put(stored[1].fragment_id, 1, b"b")
    assert writer.flush(30)
    writer.put(stored[0].fragment_id, 7, b"a again")  # a second record of one merge under one fingerprint: the first stays
    store.delete_fragment(stored[2].fragment_id)
    writer.put(stored[2].fragment_id, 2, b"gone")  # deleted meanwhile: skipped
    writer.close()
    assert store.merge_records("lab", "fp") == [(stored[0].fragment_id, 0, b"a"), (stored[1].fragment_id, 1, b"b")]
    assert not writer.put(stored[0].fragment_id, 3, b"late")  # closed: dropped, not raised into an upload
    # a stale record (another fingerprint) is replaced by a first one under the new fingerprint
    assert RecordBook(store, "fp2").save_first([(stored[1].fragment_id, 4, b"new")]) == [True]
    assert store.merge_records("lab", "fp2") == [(stored[1].fragment_id, 4, b"new")]
    assert store.merge_records("lab", "fp") == [(stored[0].fragment_id, 0, b"a")]


def test_a_long_build_reports_its_progress(store, caplog) -> None:  # noqa: ANN001
    import logging

    frags = _fragments(3, seed=13)
    stored = [store.add_fragment(f, ENCODER.encode(f), ENCODER.version, f"h{i}") for i, f in enumerate(frags[:2])]
    live = _merger(store)
    for s, f in zip(stored, frags[:2]):
        live.add(s, f, ENCODER.encode(f))
    store.add_fragment(frags[2], ENCODER.encode(frags[2]), ENCODER.version, "h2")  # committed, never merged
    rebuilt = _merger(store)
    rebuilt.progress_every_s = 0.0  # report after every fragment (a real build: every 5 s)
    with caplog.at_level(logging.INFO, logger="sgalign_server.map_merge"):
        rebuilt.warm(["lab"])
    lines = [r.getMessage() for r in caplog.records]
    assert lines[-2].startswith("building the merge state of map 'lab': 3 / 3 fragments (2 from merge records)")
    assert lines[-1].startswith("merge state of map 'lab' built: 3 fragments, 2 replayed from merge records, 1 merged")
