"""The calibration sessions database: sessions, surveyed points and the blinks captured at them.

Sessions and captured blinks live in their own SQLite file beside the daemon's state database
(``state_dir/calibration.sqlite3``): captures are bulk data (a three-point session at 200 blinks is
about 80 kB, and abandoned sessions pile up) that the small state database need not carry or back up.
The same rules hold as for the state store (both open through :func:`server.store.open_database`):
WAL, ``synchronous=FULL``, numbered migrations in ``PRAGMA user_version``, an integrity check on
open, and a single writer thread. Tables::

    sessions(id PK, created_s, name, fingerprint, blinks_default, state, result_toml, error,
             calibration_id, updated_s)
    points(session_id -> sessions, name, x, y, z, tag, required, created_s;  PK (session_id, name))
    blinks(session_id, point -> points, seq, t, toa BLOB, phase BLOB)   float64 (N,) each, NaN = missed

The records (:class:`~server.records.SessionRecord`, ``PointRecord``, ``CapturedBlink``) are in
:mod:`server.records`; the workflow on top is :mod:`server.calibration_service`.
"""

from __future__ import annotations

import os
import sqlite3
import threading
import time
from typing import Any, Callable, Iterable

import numpy as np

from .records import CapturedBlink, PointRecord, SessionRecord
from .store import open_database, transaction

DB_NAME = "calibration.sqlite3"

MIGRATIONS: tuple[str, ...] = (
    # 1: sessions, points, captured blinks
    """
    CREATE TABLE sessions (
        id             INTEGER PRIMARY KEY AUTOINCREMENT,
        created_s      REAL NOT NULL,
        name           TEXT NOT NULL DEFAULT '',
        fingerprint    TEXT NOT NULL,
        blinks_default INTEGER NOT NULL,
        state          TEXT NOT NULL DEFAULT 'open',
        result_toml    TEXT,
        error          TEXT NOT NULL DEFAULT '',
        calibration_id INTEGER,
        updated_s      REAL NOT NULL
    );
    CREATE TABLE points (
        session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
        name       TEXT NOT NULL,
        x          REAL NOT NULL,
        y          REAL NOT NULL,
        z          REAL NOT NULL,
        tag        TEXT NOT NULL,
        required   INTEGER NOT NULL,
        created_s  REAL NOT NULL,
        PRIMARY KEY (session_id, name)
    );
    CREATE TABLE blinks (
        session_id INTEGER NOT NULL,
        point      TEXT NOT NULL,
        seq        INTEGER NOT NULL,
        t          REAL NOT NULL,
        toa        BLOB NOT NULL,
        phase      BLOB NOT NULL,
        FOREIGN KEY (session_id, point) REFERENCES points(session_id, name) ON DELETE CASCADE
    );
    CREATE INDEX blinks_by_point ON blinks(session_id, point);
    """,
)

SESSION_STATES = ("open", "solved", "applied")


class SessionStore:
    """The sessions database. Synchronous and short calls; the service runs them on one thread."""

    def __init__(self, conn: sqlite3.Connection, path: str) -> None:
        self._conn = conn
        self.path = path
        self._lock = threading.Lock()

    @classmethod
    def open(cls, state_dir: str) -> "SessionStore":
        """Open (creating if needed) ``state_dir/calibration.sqlite3``, check it, migrate it."""
        path = os.path.join(state_dir, DB_NAME)
        conn = open_database(path, MIGRATIONS,
                             advice="move it aside to start without the stored calibration sessions")
        return cls(conn, path)

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def _write(self, fn: Callable[[sqlite3.Connection], Any]) -> Any:
        """Run ``fn`` in one ``BEGIN IMMEDIATE`` .. ``COMMIT`` transaction (rolled back on error)."""
        with transaction(self._conn, self._lock) as c:
            return fn(c)

    # -- sessions ----------------------------------------------------------------------------------

    def create_session(self, name: str, fingerprint: str, blinks_default: int) -> SessionRecord:
        now = time.time()
        sid = self._write(lambda c: c.execute(
            "INSERT INTO sessions (created_s, name, fingerprint, blinks_default, updated_s) VALUES (?, ?, ?, ?, ?)",
            (now, name, fingerprint, int(blinks_default), now)).lastrowid)
        rec = self.session(int(sid))
        assert rec is not None
        return rec

    def session(self, sid: int) -> SessionRecord | None:
        with self._lock:
            row = self._conn.execute("SELECT * FROM sessions WHERE id = ?", (sid,)).fetchone()
            if row is None:
                return None
            points = self._points(sid)
        return _session(row, points)

    def sessions(self) -> list[SessionRecord]:
        with self._lock:
            rows = self._conn.execute("SELECT * FROM sessions ORDER BY id").fetchall()
            return [_session(r, self._points(int(r[0]))) for r in rows]

    def _points(self, sid: int) -> tuple[PointRecord, ...]:
        rows = self._conn.execute(
            "SELECT p.session_id, p.name, p.x, p.y, p.z, p.tag, p.required, p.created_s, "
            "(SELECT COUNT(*) FROM blinks b WHERE b.session_id = p.session_id AND b.point = p.name) "
            "FROM points p WHERE p.session_id = ? ORDER BY p.created_s, p.name", (sid,)).fetchall()
        return tuple(PointRecord(int(r[0]), r[1], (float(r[2]), float(r[3]), float(r[4])), r[5], int(r[6]),
                                 int(r[8]), float(r[7])) for r in rows)

    def set_state(self, sid: int, state: str, *, result_toml: str | None = None, error: str = "",
                  calibration_id: int | None = None) -> None:
        """Change a session's state; ``result_toml`` is cleared unless given (a changed point set
        invalidates the last solve)."""
        if state not in SESSION_STATES:
            raise ValueError(f"unknown session state {state!r}")
        self._write(lambda c: c.execute(
            "UPDATE sessions SET state = ?, result_toml = ?, error = ?, calibration_id = ?, updated_s = ? "
            "WHERE id = ?", (state, result_toml, error, calibration_id, time.time(), sid)))

    def set_error(self, sid: int, error: str) -> None:
        self._write(lambda c: c.execute("UPDATE sessions SET error = ?, updated_s = ? WHERE id = ?",
                                        (error, time.time(), sid)))

    def delete_session(self, sid: int) -> bool:
        def tx(c: sqlite3.Connection) -> int:
            c.execute("DELETE FROM blinks WHERE session_id = ?", (sid,))
            c.execute("DELETE FROM points WHERE session_id = ?", (sid,))
            return c.execute("DELETE FROM sessions WHERE id = ?", (sid,)).rowcount
        return self._write(tx) > 0

    # -- points and blinks -------------------------------------------------------------------------

    def upsert_point(self, sid: int, name: str, position: tuple[float, float, float], tag: str,
                     required: int) -> None:
        """Add a point, or update the tag and blink count of an existing one (its blinks stay)."""
        now = time.time()

        def tx(c: sqlite3.Connection) -> None:
            c.execute("INSERT INTO points VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (session_id, name) "
                      "DO UPDATE SET tag = excluded.tag, required = excluded.required",
                      (sid, name, *map(float, position), tag, int(required), now))
            c.execute("UPDATE sessions SET state = 'open', result_toml = NULL, updated_s = ? WHERE id = ?",
                      (now, sid))
        self._write(tx)

    def delete_point(self, sid: int, name: str) -> bool:
        now = time.time()

        def tx(c: sqlite3.Connection) -> int:
            c.execute("DELETE FROM blinks WHERE session_id = ? AND point = ?", (sid, name))
            n = c.execute("DELETE FROM points WHERE session_id = ? AND name = ?", (sid, name)).rowcount
            if n:
                c.execute("UPDATE sessions SET state = 'open', result_toml = NULL, updated_s = ? WHERE id = ?",
                          (now, sid))
            return n
        return self._write(tx) > 0

    def add_blinks(self, sid: int, point: str, blinks: Iterable[CapturedBlink]) -> int:
        """Append captured blinks to a point; returns how many were committed."""
        rows = [(sid, point, int(b.seq), float(b.t), np.ascontiguousarray(b.toa, dtype="<f8").tobytes(),
                 np.ascontiguousarray(b.phase, dtype="<f8").tobytes()) for b in blinks]
        if rows:
            self._write(lambda c: c.executemany("INSERT INTO blinks VALUES (?, ?, ?, ?, ?, ?)", rows))
        return len(rows)

    def blinks(self, sid: int, point: str) -> list[CapturedBlink]:
        with self._lock:
            rows = self._conn.execute("SELECT seq, t, toa, phase FROM blinks WHERE session_id = ? AND point = ? "
                                      "ORDER BY rowid", (sid, point)).fetchall()
        return [CapturedBlink(int(r[0]), float(r[1]), np.frombuffer(r[2], dtype="<f8"),
                              np.frombuffer(r[3], dtype="<f8")) for r in rows]


def _session(r: tuple, points: tuple[PointRecord, ...]) -> SessionRecord:
    return SessionRecord(int(r[0]), float(r[1]), r[2], r[3], int(r[4]), r[5], r[6], r[7],
                         None if r[8] is None else int(r[8]), float(r[9]), points)
