"""The same server on the real PostgreSQL (a fresh database per test; skipped only when unreachable)."""

from __future__ import annotations

import grpc
import pytest

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings

pytestmark = pytest.mark.postgres


def test_server_on_postgresql(tmp_path, baseline_encoder, postgres_url) -> None:  # noqa: ANN001
    settings = sqlite_settings(tmp_path / "data", db=postgres_url)
    room, other = make_room(0), make_room(6)
    a_frag = make_fragment(room, range(0, 20), session="r1", seed=1, prefix="a", key="a")
    with running_server(settings, baseline_encoder) as r:
        assert r.server.maps.store.dialect == "postgresql"
        for modalities in ("P", "TR", "PSTR"):
            assert r.client.upload(make_fragment(other, range(6), session="mods", key=modalities,
                                                 modalities=modalities)).created
        a = r.client.upload(a_frag)
        b = r.client.upload(make_fragment(room, range(10, 30), session="r2", seed=2, prefix="b", key="b"))
        assert b.overlaps[0].fragment_id == a.fragment.fragment_id and b.overlaps[0].overlaps
        assert not r.client.upload(a_frag).created
        with pytest.raises(grpc.RpcError) as err:
            r.client.upload(a_frag.replace(nodes=a_frag.nodes[:5], edges=()))
        assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS
        assert r.client.delete_session("lab", "mods") and len(r.client.list_fragments("lab")) == 2
        matches = r.client.match(b.fragment.fragment_id, map_id="lab", top_k=3)
        overlap = r.client.overlap(b.fragment.fragment_id, map_id="lab")
        assert overlap.results[0].fragment_id == a.fragment.fragment_id
        _, back, _ = r.client.get_fragment(a.fragment.fragment_id)
        assert back == a_frag
    with running_server(settings, baseline_encoder) as r:  # restart on the same database
        assert r.client.match(b.fragment.fragment_id, map_id="lab", top_k=3) == matches
        assert r.client.overlap(b.fragment.fragment_id, map_id="lab") == overlap
        assert [f.key for f in r.client.list_fragments()] == ["a", "b"]


def test_names_past_the_index_entry_size_are_refused_by_field(tmp_path, baseline_encoder, postgres_url) -> None:  # noqa: ANN001
    """Map, session and key names sit in unique B-tree indexes (PostgreSQL caps an entry at 2,704
    bytes): 2,000 UTF-8 bytes store; more are RESOURCE_EXHAUSTED naming the field, not INTERNAL."""
    fragment = make_fragment(make_room(0), range(5), session="r1", key="k")
    wide = "地" * 666  # 1,998 bytes: within max_string's 2,000 characters in either case
    with running_server(sqlite_settings(tmp_path / "data", db=postgres_url), baseline_encoder) as r:
        assert r.client.upload(fragment.replace(map_id=wide, session=wide, key=wide)).created
        for field in ("map_id", "session", "key"):
            with pytest.raises(grpc.RpcError) as err:
                r.client.upload(fragment.replace(**{field: wide + "地"}))
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert err.value.details().startswith(f"{field}: 2001 bytes (UTF-8) exceed the limit of 2000")
        assert [f.map_id for f in r.client.list_fragments()] == [wide]
