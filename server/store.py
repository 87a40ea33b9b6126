"""Persistent state: SQLite (stdlib ``sqlite3``) in the daemon's ``state_dir``.

WAL journal, ``synchronous=FULL`` so a committed transaction survives a power cut, numbered schema
migrations recorded in ``PRAGMA user_version``, ``PRAGMA integrity_check`` on open. Every write
method commits before it returns, so anything the API acknowledged survives ``kill -9``.
:func:`open_database` and :func:`transaction` keep these rules for every xrloc database (the
calibration sessions' file too). One :class:`Store` is the only writer; its methods are synchronous
and short, and the daemon calls them from a single dedicated thread (:meth:`Store.executor`) so the
event loop never blocks on an fsync.

Tables::

    tags(eui PK, name, rate_hz, enabled, registered, created_s, updated_s)
    assignments(eui PK -> tags, short_id UNIQUE, slot, period_slots, rate_hz, epoch, updated_s)
    calibrations(id PK, created_s, name, fingerprint, toml, active)
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import sqlite3
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, Iterator, Sequence

from .errors import StoreError
from .records import CalibrationRecord, TagAssignment, TagRecord

__all__ = ["DB_NAME", "MIGRATIONS", "Store", "StoreError", "open_database", "transaction"]

DB_NAME = "xrloc.sqlite3"
BUSY_TIMEOUT_S = 5.0
"""A second process (an operator's sqlite3 shell) may hold a read lock briefly; wait, don't fail."""

MIGRATIONS: tuple[str, ...] = (
    # 1: tags, their slot assignments, calibrations
    """
    CREATE TABLE tags (
        eui        TEXT PRIMARY KEY,
        name       TEXT NOT NULL DEFAULT '',
        rate_hz    REAL NOT NULL,
        enabled    INTEGER NOT NULL DEFAULT 1,
        registered INTEGER NOT NULL DEFAULT 0,
        created_s  REAL NOT NULL,
        updated_s  REAL NOT NULL
    );
    CREATE TABLE assignments (
        eui          TEXT PRIMARY KEY REFERENCES tags(eui) ON DELETE CASCADE,
        short_id     INTEGER NOT NULL UNIQUE,
        slot         INTEGER NOT NULL,
        period_slots INTEGER NOT NULL,
        rate_hz      REAL NOT NULL,
        epoch        INTEGER NOT NULL,
        updated_s    REAL NOT NULL
    );
    CREATE TABLE calibrations (
        id          INTEGER PRIMARY KEY AUTOINCREMENT,
        created_s   REAL NOT NULL,
        name        TEXT NOT NULL DEFAULT '',
        fingerprint TEXT NOT NULL,
        toml        TEXT NOT NULL,
        active      INTEGER NOT NULL DEFAULT 0
    );
    CREATE UNIQUE INDEX calibrations_one_active ON calibrations(active) WHERE active = 1;
    """,
)


def open_database(path: str, migrations: Sequence[str], *, advice: str) -> sqlite3.Connection:
    """Open (creating it and its directory if needed) the SQLite file ``path`` the xrloc way.

    WAL journal, ``synchronous=FULL``, foreign keys on, ``PRAGMA integrity_check``, then
    ``migrations[n]`` (a script of ``;``-separated statements) applied for every ``n`` from
    ``PRAGMA user_version`` on, each in one transaction with its version bump. The connection is in
    autocommit mode (transactions through :func:`transaction`) and usable from any one thread at a
    time. ``advice`` ends the message of a :class:`StoreError` for a broken file ("move it aside ...").
    """
    state_dir = os.path.dirname(path) or "."
    try:
        os.makedirs(state_dir, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"cannot create state directory {state_dir}: {exc.strerror}") from None
    conn: sqlite3.Connection | None = None
    try:
        conn = sqlite3.connect(path, timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        ok = conn.execute("PRAGMA integrity_check").fetchone()[0]
    except sqlite3.DatabaseError as exc:
        if conn is not None:
            conn.close()
        raise StoreError(f"{path}: not a usable SQLite database ({exc}); {advice}") from None
    if ok != "ok":
        conn.close()
        raise StoreError(f"{path}: integrity check failed ({ok}); {advice}")
    try:
        _migrate(conn, path, migrations)
    except BaseException:
        conn.close()
        raise
    return conn


def _migrate(conn: sqlite3.Connection, path: str, migrations: Sequence[str]) -> None:
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    if version > len(migrations):
        raise StoreError(f"{path}: schema version {version} is newer than this xrloc "
                         f"({len(migrations)}); upgrade xrloc")
    lock = threading.Lock()  # nobody else has the connection yet
    for n in range(version, len(migrations)):
        with transaction(conn, lock) as c:
            # executescript() would COMMIT first; split so the migration and its version bump are atomic
            for stmt in (s.strip() for s in migrations[n].split(";")):
                if stmt:
                    c.execute(stmt)
            c.execute(f"PRAGMA user_version = {n + 1}")


@contextlib.contextmanager
def transaction(conn: sqlite3.Connection, lock: threading.Lock) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` .. ``COMMIT`` on ``conn`` (autocommit mode) holding ``lock``, the writer's.

    Any exception in the block (or from the commit) rolls the whole transaction back and propagates.
    """
    with lock:
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException:
            # SQLite may already have rolled back (disk full, I/O error): keep the first exception
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise


class Store:
    """The daemon's database. Open with :meth:`open`; thread-safe, one connection, one writer."""

    def __init__(self, conn: sqlite3.Connection, path: str) -> None:
        self._conn = conn
        self.path = path
        self._lock = threading.Lock()
        self._executor: ThreadPoolExecutor | None = None

    # -- lifecycle ---------------------------------------------------------------------------------

    @classmethod
    def open(cls, state_dir: str) -> "Store":
        """Open (creating if needed) ``state_dir/xrloc.sqlite3``, check it, migrate it."""
        path = os.path.join(state_dir, DB_NAME)
        conn = open_database(path, MIGRATIONS, advice="restore a backup or move it aside to start fresh")
        return cls(conn, path)

    @property
    def schema_version(self) -> int:
        with self._lock:
            return int(self._conn.execute("PRAGMA user_version").fetchone()[0])

    def executor(self) -> ThreadPoolExecutor:
        """The single thread through which the daemon calls this store."""
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="xrloc-store")
        return self._executor

    async def call(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """``fn(*args, **kw)`` (a method of this store) on the store's thread; the loop never waits on an fsync."""
        return await asyncio.get_running_loop().run_in_executor(self.executor(), functools.partial(fn, *args, **kw))

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Queue ``fn(*args)`` on the store's thread without waiting (writes run in submission order)."""
        return self.executor().submit(fn, *args)

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        with self._lock:
            self._conn.close()

    # -- transactions ------------------------------------------------------------------------------

    def _tx(self) -> contextlib.AbstractContextManager[sqlite3.Connection]:
        return transaction(self._conn, self._lock)

    # -- tags --------------------------------------------------------------------------------------

    def tags(self) -> list[TagRecord]:
        with self._lock:
            rows = self._conn.execute("SELECT * FROM tags ORDER BY created_s, eui").fetchall()
        return [_tag(r) for r in rows]

    def tag(self, eui: str) -> TagRecord | None:
        with self._lock:
            row = self._conn.execute("SELECT * FROM tags WHERE eui = ?", (eui,)).fetchone()
        return None if row is None else _tag(row)

    def add_tag(self, eui: str, *, name: str = "", rate_hz: float, enabled: bool = True,
                registered: bool = True) -> TagRecord:
        """Insert a tag; raises :class:`KeyError` if it exists. Committed on return."""
        now = time.time()
        with self._tx() as c:
            if c.execute("SELECT 1 FROM tags WHERE eui = ?", (eui,)).fetchone():
                raise KeyError(eui)
            c.execute("INSERT INTO tags VALUES (?, ?, ?, ?, ?, ?, ?)",
                      (eui, name, float(rate_hz), int(enabled), int(registered), now, now))
        rec = self.tag(eui)
        assert rec is not None
        return rec

    def update_tag(self, eui: str, **changes: Any) -> TagRecord:
        """Change ``name``, ``rate_hz``, ``enabled`` or ``registered``; raises :class:`KeyError`."""
        allowed = {"name", "rate_hz", "enabled", "registered"}
        bad = set(changes) - allowed
        if bad:
            raise ValueError(f"cannot change {', '.join(sorted(bad))}")
        with self._tx() as c:
            if not c.execute("SELECT 1 FROM tags WHERE eui = ?", (eui,)).fetchone():
                raise KeyError(eui)
            for k, v in changes.items():
                c.execute(f"UPDATE tags SET {k} = ? WHERE eui = ?",
                          (int(v) if isinstance(v, bool) else v, eui))
            c.execute("UPDATE tags SET updated_s = ? WHERE eui = ?", (time.time(), eui))
        rec = self.tag(eui)
        assert rec is not None
        return rec

    def delete_tag(self, eui: str) -> bool:
        """Delete a tag and its assignment; ``False`` if there was none."""
        with self._tx() as c:
            n = c.execute("DELETE FROM tags WHERE eui = ?", (eui,)).rowcount
        return n > 0

    # -- assignments -------------------------------------------------------------------------------

    def assignments(self) -> list[TagAssignment]:
        with self._lock:
            rows = self._conn.execute(
                "SELECT eui, short_id, slot, period_slots, rate_hz, epoch FROM assignments ORDER BY slot"
            ).fetchall()
        return [TagAssignment(r[0], int(r[1]), int(r[2]), int(r[3]), float(r[4]), int(r[5])) for r in rows]

    def save_assignment(self, a: TagAssignment, *, default_rate_hz: float | None = None) -> None:
        """Record a tag's slot (creating a joined, unregistered tag row if needed); replaces the old one.

        A short id held by another tag is released: the MAC just gave it to this one.
        """
        now = time.time()
        with self._tx() as c:
            if not c.execute("SELECT 1 FROM tags WHERE eui = ?", (a.eui,)).fetchone():
                rate = a.rate_hz if default_rate_hz is None else default_rate_hz
                c.execute("INSERT INTO tags VALUES (?, '', ?, 1, 0, ?, ?)", (a.eui, float(rate), now, now))
            c.execute("DELETE FROM assignments WHERE short_id = ? AND eui != ?", (a.short_id, a.eui))
            c.execute("INSERT OR REPLACE INTO assignments VALUES (?, ?, ?, ?, ?, ?, ?)",
                      (a.eui, a.short_id, a.slot, a.period_slots, float(a.rate_hz), a.epoch, now))

    def clear_assignment(self, eui: str) -> None:
        with self._tx() as c:
            c.execute("DELETE FROM assignments WHERE eui = ?", (eui,))

    # -- calibrations ------------------------------------------------------------------------------

    def add_calibration(self, toml_text: str, fingerprint: str, *, name: str = "",
                        activate: bool = True) -> CalibrationRecord:
        """Store a calibration's TOML text (as validated by its owner); optionally make it active."""
        if not isinstance(toml_text, str) or not toml_text.strip():
            raise ValueError("calibration text is empty")
        with self._tx() as c:
            if activate:
                c.execute("UPDATE calibrations SET active = 0 WHERE active = 1")
            cur = c.execute("INSERT INTO calibrations (created_s, name, fingerprint, toml, active) "
                            "VALUES (?, ?, ?, ?, ?)", (time.time(), name, fingerprint, toml_text, int(activate)))
            cid = int(cur.lastrowid)
        rec = self.calibration(cid)
        assert rec is not None
        return rec

    def calibration(self, cid: int) -> CalibrationRecord | None:
        with self._lock:
            row = self._conn.execute("SELECT * FROM calibrations WHERE id = ?", (cid,)).fetchone()
        return None if row is None else _cal(row)

    def calibrations(self) -> list[CalibrationRecord]:
        with self._lock:
            rows = self._conn.execute("SELECT * FROM calibrations ORDER BY id").fetchall()
        return [_cal(r) for r in rows]

    def active_calibration(self, fingerprint: str | None = None) -> CalibrationRecord | None:
        """The active calibration, only if it was made for ``fingerprint`` when one is given."""
        with self._lock:
            row = self._conn.execute("SELECT * FROM calibrations WHERE active = 1").fetchone()
        if row is None:
            return None
        rec = _cal(row)
        return rec if fingerprint is None or rec.fingerprint == fingerprint else None

    def activate_calibration(self, cid: int) -> None:
        with self._tx() as c:
            if not c.execute("SELECT 1 FROM calibrations WHERE id = ?", (cid,)).fetchone():
                raise KeyError(cid)
            c.execute("UPDATE calibrations SET active = 0 WHERE active = 1")
            c.execute("UPDATE calibrations SET active = 1 WHERE id = ?", (cid,))


def _tag(r: tuple) -> TagRecord:
    return TagRecord(r[0], r[1], float(r[2]), bool(r[3]), bool(r[4]), float(r[5]), float(r[6]))


def _cal(r: tuple) -> CalibrationRecord:
    return CalibrationRecord(int(r[0]), float(r[1]), r[2], r[3], r[4], bool(r[5]))
