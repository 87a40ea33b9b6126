"""The SQLite state store: migrations, integrity, durability of every acknowledged write."""

import os
import sqlite3
import subprocess
import sys
import textwrap

import pytest

from server.records import TagAssignment
from server.calibration_store import SessionStore
from server.store import DB_NAME, MIGRATIONS, Store, StoreError, open_database


@pytest.fixture
def store(tmp_path):
    s = Store.open(str(tmp_path))
    yield s
    s.close()


def test_fresh_store_is_migrated_and_in_wal_mode(store, tmp_path):
    assert store.schema_version == len(MIGRATIONS)
    conn = sqlite3.connect(tmp_path / DB_NAME)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"tags", "assignments", "calibrations"} <= tables
    conn.close()


def test_tags_round_trip_and_reopen(tmp_path):
    s = Store.open(str(tmp_path))
    s.add_tag("70b3d5499a1c0001", name="left hand", rate_hz=50.0)
    s.add_tag("70b3d5499a1c0002", rate_hz=100.0, enabled=False)
    with pytest.raises(KeyError):
        s.add_tag("70b3d5499a1c0001", rate_hz=1.0)
    s.update_tag("70b3d5499a1c0002", enabled=True, rate_hz=20.0)
    s.close()
    s = Store.open(str(tmp_path))
    tags = {t.eui: t for t in s.tags()}
    assert tags["70b3d5499a1c0001"].name == "left hand" and tags["70b3d5499a1c0001"].registered
    assert tags["70b3d5499a1c0002"].enabled and tags["70b3d5499a1c0002"].rate_hz == 20.0
    with pytest.raises(ValueError):
        s.update_tag("70b3d5499a1c0002", short_id=4)
    with pytest.raises(KeyError):
        s.update_tag("ffffffffffffffff", name="x")
    s.close()


def test_assignment_creates_joined_tag_and_follows_deletes(store):
    store.save_assignment(TagAssignment("00000000000000aa", 3, 7, 10, 100.0, 1))
    [t] = store.tags()
    assert t.eui == "00000000000000aa" and not t.registered and t.rate_hz == 100.0
    # a re-slot replaces; the short id moving to another tag releases it from the first
    store.save_assignment(TagAssignment("00000000000000aa", 3, 8, 10, 100.0, 2))
    store.save_assignment(TagAssignment("00000000000000bb", 3, 9, 10, 100.0, 2))
    assert [(a.eui, a.slot) for a in store.assignments()] == [("00000000000000bb", 9)]
    assert store.delete_tag("00000000000000bb")
    assert store.assignments() == []
    assert not store.delete_tag("00000000000000bb")


def test_one_active_calibration(store):
    a = store.add_calibration("[bias]\nx = 1\n", "fp1", name="first")
    b = store.add_calibration("[bias]\nx = 2\n", "fp1")
    assert not store.calibration(a.id).active and store.calibration(b.id).active
    assert store.active_calibration("fp1").id == b.id
    assert store.active_calibration("other-array") is None
    store.activate_calibration(a.id)
    assert store.active_calibration().id == a.id
    with pytest.raises(KeyError):
        store.activate_calibration(999)
    with pytest.raises(ValueError):
        store.add_calibration("  ", "fp1")


def test_newer_schema_is_refused(tmp_path):
    Store.open(str(tmp_path)).close()
    conn = sqlite3.connect(tmp_path / DB_NAME)
    conn.execute(f"PRAGMA user_version = {len(MIGRATIONS) + 1}")
    conn.close()
    with pytest.raises(StoreError, match="newer"):
        Store.open(str(tmp_path))


def test_garbage_file_is_refused_with_advice(tmp_path):
    (tmp_path / DB_NAME).write_bytes(b"this is not a database" * 100)
    with pytest.raises(StoreError, match="move it aside"):
        Store.open(str(tmp_path))


def test_failed_transaction_leaves_nothing(store):
    store.add_tag("0000000000000001", rate_hz=10.0)
    with pytest.raises(sqlite3.IntegrityError):
        # the second insert breaks NOT NULL: the first one must roll back with it
        with store._tx() as c:
            c.execute("INSERT INTO tags VALUES ('0000000000000002', '', 1.0, 1, 1, 0, 0)")
            c.execute("INSERT INTO tags VALUES ('0000000000000003', NULL, 1.0, 1, 1, 0, 0)")
    assert [t.eui for t in store.tags()] == ["0000000000000001"]


def test_failed_migration_keeps_the_previous_version(tmp_path):
    # migration 2 breaks after its first statement: neither that statement nor the version bump stay
    path = str(tmp_path / "x.sqlite3")
    steps = ("CREATE TABLE a (x INTEGER)", "CREATE TABLE b (x INTEGER); CREATE TABLE a (y INTEGER)")
    with pytest.raises(sqlite3.OperationalError, match="already exists"):
        open_database(path, steps, advice="move it aside")
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    assert {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")} == {"a"}
    conn.close()
    fixed = open_database(path, (steps[0], "CREATE TABLE b (x INTEGER)"), advice="move it aside")
    assert fixed.execute("PRAGMA user_version").fetchone()[0] == 2
    assert fixed.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert fixed.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    fixed.close()


def test_both_databases_share_a_state_dir_and_reopen(tmp_path):
    s, c = Store.open(str(tmp_path)), SessionStore.open(str(tmp_path))
    s.add_tag("0000000000000001", rate_hz=10.0)
    sid = c.create_session("desk", "fp1", 50).id
    s.close()
    c.close()
    assert {"xrloc.sqlite3", "calibration.sqlite3"} <= set(os.listdir(tmp_path))  # names existing dirs use
    s, c = Store.open(str(tmp_path)), SessionStore.open(str(tmp_path))
    assert [t.eui for t in s.tags()] == ["0000000000000001"]
    assert c.session(sid).name == "desk"
    s.close()
    c.close()


def test_garbage_sessions_file_is_refused_with_advice(tmp_path):
    (tmp_path / "calibration.sqlite3").write_bytes(b"not sqlite" * 100)
    with pytest.raises(StoreError, match="move it aside to start without the stored calibration sessions"):
        SessionStore.open(str(tmp_path))
    Store.open(str(tmp_path)).close()  # the state database beside it is unaffected


def test_acknowledged_writes_survive_kill_9(tmp_path):
    # a child acknowledges each write on stdout after the method returned, then is killed mid-stream
    code = textwrap.dedent(f"""
        import sys
        from server.store import Store
        s = Store.open({str(tmp_path)!r})
        for i in range(10_000):
            s.add_tag(f"{{i:016x}}", rate_hz=1.0)
            print(i, flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    acked = -1
    for line in proc.stdout:
        acked = int(line)
        if acked >= 40:
            break
    proc.kill()
    proc.wait()
    proc.stdout.close()
    s = Store.open(str(tmp_path))
    have = {t.eui for t in s.tags()}
    s.close()
    assert all(f"{i:016x}" in have for i in range(acked + 1))
