"""`sgalign-server backup` while the server runs, `restore` into an empty store (SQLite and
PostgreSQL, across backends too): the restored server answers exactly as the original did."""

from __future__ import annotations

import io
import json
import tarfile

import pytest

from sgalign_server.backup import read_manifest, restore
from sgalign_server.cli import main as server_main

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings


#: The highest fragment id and node id _fill hands out: its last fragment's, deleted (6 + 12 + 14 + 14 nodes).
DELETED_FRAGMENT, DELETED_NODE = 4, 46


def _fill(client) -> list[str]:  # noqa: ANN001
    room, other = make_room(0), make_room(5)
    ids = [client.upload(make_fragment(room, range(0, 14), session="r1", seed=1, prefix="a", key="a")),
           client.upload(make_fragment(room, range(8, 22), session="r2", seed=2, prefix="b", key="b")),
           client.upload(make_fragment(other, range(0, 12), map_id="hall", session="r3", seed=3, prefix="c"))]
    last = client.upload(make_fragment(room, range(3, 9), session="r5", seed=5))
    assert (int(last.fragment.fragment_id), max(last.node_ids)) == (DELETED_FRAGMENT, DELETED_NODE)
    client.delete_fragment(last.fragment.fragment_id)
    return [r.fragment.fragment_id for r in ids]


def _state(client, ids):  # noqa: ANN001, ANN202
    def rows(reply):  # noqa: ANN001, ANN202
        return [(r.node_key, [(m.node_id, m.fragment_id, round(m.similarity, 5)) for m in r.matches]) for r in reply.nodes]

    return {
        "maps": [(m.map_id, m.num_fragments, m.num_nodes) for m in client.list_maps()],
        "fragments": [(f.fragment_id, f.key, f.content_hash, f.num_nodes) for f in client.list_fragments()],
        "matches": [rows(client.match(q, top_k=3)) for q in ids],
        "overlap": [[(o.fragment_id, round(o.alignment_score, 5), o.mutual_matches) for o in client.overlap(q).results]
                    for q in ids],
        "graph": sorted(n.cluster_id for n in client.unified_graph("lab").nodes),
    }


def _backup_running(tmp_path, baseline_encoder, source_db: str = ""):  # noqa: ANN001, ANN202
    settings = sqlite_settings(tmp_path / "src", db=source_db)
    archive = tmp_path / "backup.tar.gz"
    with running_server(settings, baseline_encoder) as r:
        ids = _fill(r.client)
        expected = _state(r.client, ids)
        db_args = ["--db", source_db] if source_db else []
        assert server_main(["backup", "--data-dir", str(settings.data_dir), *db_args, "--out", str(archive)]) == 0
        r.client.upload(make_fragment(make_room(7), range(6), session="late", seed=7))  # after the backup
    return archive, ids, expected


def _restore_and_compare(tmp_path, baseline_encoder, archive, ids, expected, target_db: str = "") -> None:  # noqa: ANN001
    target = sqlite_settings(tmp_path / "restored", db=target_db)
    db_args = ["--db", target_db] if target_db else []
    assert server_main(["restore", str(archive), "--data-dir", str(target.data_dir), *db_args]) == 0
    assert target.snapshot_path.exists()
    with running_server(target, baseline_encoder) as r:
        assert _state(r.client, ids) == expected
        late = r.client.upload(make_fragment(make_room(7), range(6), session="late", seed=7))
        # ids continue past every id the original handed out, the deleted fragment's too
        assert int(late.fragment.fragment_id) > DELETED_FRAGMENT and min(late.node_ids) > DELETED_NODE
    # a second restore into the now non-empty store is refused
    assert server_main(["restore", str(archive), "--data-dir", str(target.data_dir), *db_args]) == 2


def test_backup_restore_sqlite(tmp_path, baseline_encoder) -> None:
    archive, ids, expected = _backup_running(tmp_path, baseline_encoder)
    info = read_manifest(archive)
    assert info.rows["fragments"] == 3 and info.has_index and info.last_seq == 5
    with tarfile.open(archive) as tar:
        assert {"manifest.json", "index.faiss", "tables/fragments.jsonl"} <= set(tar.getnames())
    _restore_and_compare(tmp_path, baseline_encoder, archive, ids, expected)


def test_backup_restore_postgres_and_across_backends(tmp_path, baseline_encoder, postgres_url) -> None:
    archive, ids, expected = _backup_running(tmp_path, baseline_encoder, source_db=postgres_url)
    _restore_and_compare(tmp_path / "to-sqlite", baseline_encoder, archive, ids, expected)
    from sgalign_server.store.testing import temporary_postgres_database

    with temporary_postgres_database(prefix="sgalign_restore") as url:
        _restore_and_compare(tmp_path / "to-pg", baseline_encoder, archive, ids, expected, target_db=url)


def test_a_backup_of_an_older_schema_restores_into_this_server(tmp_path, baseline_encoder, postgres_url) -> None:
    """A store left at schema 0002 (before the merge records) by an older server, backed up by that
    schema: restored here (into a new SQLite store, and into an empty PostgreSQL store a server
    created at the head, brought down to the archive's revision first), its rows are migrated to
    the head and the server answers as before."""
    from sgalign_server.store.db import make_engine, migrate
    from sgalign_server.store.repository import Store
    from sgalign_server.store.testing import temporary_postgres_database

    settings = sqlite_settings(tmp_path / "src")
    with running_server(settings, baseline_encoder) as r:
        ids = _fill(r.client)
        expected = _state(r.client, ids)
    engine = make_engine(settings.db_url, create=False)
    migrate(engine, "0002", down=True)
    engine.dispose()
    archive = tmp_path / "old.tar.gz"
    assert server_main(["backup", "--data-dir", str(settings.data_dir), "--out", str(archive)]) == 0
    info = read_manifest(archive)
    assert info.revision == "0002" and "merge_records" not in info.rows and info.rows["fragments"] == 3
    _restore_and_compare(tmp_path / "to-sqlite", baseline_encoder, archive, ids, expected)  # a new store
    with temporary_postgres_database(prefix="sgalign_restore_old") as url:
        Store.open(url).close()  # an empty store at the head, brought down to 0002 on PostgreSQL too
        _restore_and_compare(tmp_path / "to-pg", baseline_encoder, archive, ids, expected, target_db=url)


def _edited(archive, out, name: str, edit):  # noqa: ANN001, ANN202
    """A copy of ``archive`` at ``out`` with member ``name``'s bytes replaced by ``edit(bytes)``."""
    with tarfile.open(archive) as src, tarfile.open(out, "w:gz") as dst:
        for member in src.getmembers():
            data = src.extractfile(member).read()
            if member.name == name:
                data = edit(data)
            member.size = len(data)
            dst.addfile(member, io.BytesIO(data))
    return out


def test_an_archive_of_an_unknown_schema_is_refused(tmp_path, baseline_encoder) -> None:
    archive, _, _ = _backup_running(tmp_path, baseline_encoder)
    newer = _edited(archive, tmp_path / "newer.tar.gz", "manifest.json",
                    lambda data: json.dumps({**json.loads(data), "revision": "9999"}).encode())
    target = tmp_path / "r" / "sgalign.db"
    with pytest.raises(ValueError, match="'9999' is not one this server knows"):
        restore(newer, f"sqlite:///{target}", tmp_path / "r" / "index.faiss")
    assert not target.exists()  # refused before anything was created


def test_corrupted_archive_is_refused(tmp_path, baseline_encoder) -> None:
    archive, _, _ = _backup_running(tmp_path, baseline_encoder)

    def corrupt(data: bytes) -> bytes:
        assert b'"a1"' in data
        return data.replace(b'"a1"', b'"aX"', 1)

    bad = _edited(archive, tmp_path / "bad.tar.gz", "tables/nodes.jsonl", corrupt)
    with pytest.raises(ValueError, match="checksum"):
        restore(bad, f"sqlite:///{tmp_path / 'r' / 'sgalign.db'}", tmp_path / "r" / "index.faiss")


def test_an_archive_without_id_counters_restores_past_the_ids_its_change_log_names(tmp_path, baseline_encoder) -> None:
    """Archives written before the manifest carried ``id_high``: the change log's tombstones still
    name the deleted fragment's and nodes' ids, and the restored counters start past them."""
    archive, ids, expected = _backup_running(tmp_path, baseline_encoder)
    assert json.loads(tarfile.open(archive).extractfile("manifest.json").read())["id_high"]["fragments"] == DELETED_FRAGMENT
    older = _edited(archive, tmp_path / "older.tar.gz", "manifest.json",
                    lambda data: json.dumps({k: v for k, v in json.loads(data).items() if k != "id_high"}).encode())
    _restore_and_compare(tmp_path / "restored-older", baseline_encoder, older, ids, expected)


def test_bad_archives_and_outputs_are_clear_errors(tmp_path, baseline_encoder, capsys) -> None:  # noqa: ANN001
    garbage = tmp_path / "garbage.tar.gz"
    garbage.write_text("not an archive")
    target = tmp_path / "restored"
    for archive, reason in ((garbage, "not a gzip file"), (tmp_path, "Is a directory"),
                            (tmp_path / "missing.tar.gz", "No such file")):
        assert server_main(["restore", str(archive), "--data-dir", str(target)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"sgalign-server restore: error: archive {archive}: not a readable backup archive")
        assert reason in err and "Traceback" not in err
    assert not target.exists()  # refused before the data folder was made
    source = tmp_path / "src"
    with running_server(sqlite_settings(source), baseline_encoder):  # a store to back up
        pass
    out = tmp_path / "out"
    out.mkdir()
    assert server_main(["backup", "--data-dir", str(source), "--out", str(out)]) == 2
    assert "--out: " in capsys.readouterr().err and sorted(p.name for p in tmp_path.iterdir()) == [
        "garbage.tar.gz", "out", "src"]  # no partial archive left behind
