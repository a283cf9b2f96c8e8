"""Concurrent uploads into one map keep the map's merge state: a fragment this process committed
and has not merged yet is never mistaken for another replica's write (which drops the state and
makes the next merge rebuild the whole map from the store)."""

from __future__ import annotations

import logging
import threading
import time

from sgalign_client.client import MapClient

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings


def test_own_committed_uploads_do_not_drop_the_merge_state(tmp_path, baseline_encoder, caplog) -> None:  # noqa: ANN001
    settings = sqlite_settings(tmp_path / "data", workers=8, follow_interval_s=0.05)
    room = make_room(70, n=12, points=16)
    caplog.set_level(logging.INFO, logger="sgalign_server.index.follower")
    with running_server(settings, baseline_encoder) as r:
        maps = r.server.maps
        assert r.server.follower is not None and maps.merge_watcher is not None
        r.client.upload(make_fragment(room, range(0, 8), session="first", key="first", seed=1))
        entry = maps.merger._entry("lab")
        summary = maps._summary

        def slow_summary(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202 - widens commit -> merge
            time.sleep(0.2)  # four follower polls while the fragment is committed but not merged
            return summary(*args, **kwargs)

        maps._summary = slow_summary
        errors: list[BaseException] = []

        def upload(c: int) -> None:
            try:
                with MapClient(r.target, timeout=60) as client:
                    client.upload(make_fragment(room, range(c % 5, c % 5 + 7), session=f"robot{c}", key=f"k{c}",
                                                seed=10 + c))
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [threading.Thread(target=upload, args=(c,)) for c in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not errors, errors
        dropped = [rec.getMessage() for rec in caplog.records if "changed by another process" in rec.getMessage()]
        assert dropped == []
        assert maps.merger._entry("lab") is entry  # never rebuilt
        assert len(entry.stored) == 7 and not maps.merge_watcher.pending


def test_upload_compute_setting(tmp_path, baseline_encoder, monkeypatch) -> None:  # noqa: ANN001
    """The CPU-bound upload stages run at most SGALIGN_UPLOAD_COMPUTE at once (default: the CPUs)."""
    import os

    import pytest

    from sgalign_server.maps import Maps

    monkeypatch.setenv("SGALIGN_UPLOAD_COMPUTE", "3")
    with running_server(sqlite_settings(tmp_path / "a"), baseline_encoder) as r:
        assert r.server.maps.upload_compute == 3
    monkeypatch.delenv("SGALIGN_UPLOAD_COMPUTE")
    with running_server(sqlite_settings(tmp_path / "b"), baseline_encoder) as r:
        maps = r.server.maps
        assert maps.upload_compute == max(1, os.cpu_count() or 1)
        with pytest.raises(ValueError, match="must be >= 1"):
            Maps(maps.store, maps.index, maps.encoder, upload_compute=0)
        monkeypatch.setenv("SGALIGN_UPLOAD_COMPUTE", "many")
        with pytest.raises(ValueError, match="SGALIGN_UPLOAD_COMPUTE: an integer"):
            Maps(maps.store, maps.index, maps.encoder)


def test_retry_while_the_original_is_committed_but_not_merged(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    """A retry of an upload (same key and content) that arrives between the original's commit and
    its merge gets the original, with its pose, and the fragment is merged once."""
    room = make_room(71, n=10, points=16)
    with running_server(sqlite_settings(tmp_path / "data", workers=4), baseline_encoder) as r:
        maps = r.server.maps
        r.client.upload(make_fragment(room, range(0, 7), session="first", key="first", seed=1))
        fragment = make_fragment(room, range(2, 9), session="second", key="retried", seed=2)
        summary, entered, release = maps._summary, threading.Event(), threading.Event()

        def held_summary(loaded, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
            if loaded.stored.key == "retried" and not entered.is_set():
                entered.set()  # the original: committed, not merged yet
                assert release.wait(timeout=30)
            return summary(loaded, *args, **kwargs)

        maps._summary = held_summary
        replies: dict[str, object] = {}

        def original() -> None:
            with MapClient(r.target, timeout=60) as client:
                replies["original"] = client.upload(fragment)

        t = threading.Thread(target=original)
        t.start()
        assert entered.wait(timeout=30)
        retry = r.client.upload(fragment)  # the retry, while the original waits before its merge
        release.set()
        t.join(timeout=60)
        first = replies["original"]
        assert first.created and not retry.created
        assert retry.fragment.fragment_id == first.fragment.fragment_id
        assert retry.pose.fragment_id == first.pose.fragment_id == first.fragment.fragment_id
        assert list(retry.pose.transform.matrix) == list(first.pose.transform.matrix)
        assert len(maps.merger._entry("lab").stored) == 2
