"""The service's durable state: one SQLite database (WAL, synchronous=FULL) beside a folder per session.

Tables: sessions, keys, solves, frames (the latest solution of every frame) and events (the per-session log,
ids increasing from 1). Every write is one transaction committed before the caller acknowledges it, so a
kill -9 at any moment loses nothing that was answered or streamed. One writer connection behind a lock;
readers get a connection per thread (WAL lets them read while the writer commits).
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..jsonutil import json_default

SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
  id TEXT PRIMARY KEY, name TEXT UNIQUE NOT NULL, created TEXT NOT NULL, fingerprint TEXT NOT NULL,
  doc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS keys (
  sid TEXT NOT NULL, frame INTEGER NOT NULL, params TEXT NOT NULL, PRIMARY KEY (sid, frame));
CREATE TABLE IF NOT EXISTS solves (
  sid TEXT NOT NULL, id INTEGER NOT NULL, state TEXT NOT NULL, doc TEXT NOT NULL, PRIMARY KEY (sid, id));
CREATE TABLE IF NOT EXISTS frames (
  sid TEXT NOT NULL, frame INTEGER NOT NULL, params TEXT NOT NULL, stats TEXT NOT NULL, solve INTEGER NOT NULL,
  basis TEXT NOT NULL, PRIMARY KEY (sid, frame));
CREATE TABLE IF NOT EXISTS events (
  sid TEXT NOT NULL, id INTEGER NOT NULL, type TEXT NOT NULL, time TEXT NOT NULL, data TEXT NOT NULL,
  PRIMARY KEY (sid, id));
"""
ACTIVE = ("queued", "running")


def now_iso() -> str:
    """The current time as an ISO 8601 UTC string."""
    return datetime.now(UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


def iso_of(t: float) -> str:
    """A POSIX time as an ISO 8601 UTC string."""
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


@dataclass
class Event:
    """One entry of a session's log."""

    id: int
    type: str
    time: str
    data: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """The event as the API shows it."""
        return {"id": self.id, "type": self.type, "time": self.time, "data": self.data}


def _dumps(o: Any) -> str:
    return json.dumps(o, separators=(",", ":"), allow_nan=False, default=json_default)


def clean_json(o: Any) -> Any:
    """`o` with NaN/inf replaced by None and numpy values made plain (stats from the solver)."""
    import math

    if isinstance(o, dict):
        return {str(k): clean_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean_json(v) for v in o]
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, bool | int | str) or o is None:
        return o
    try:
        return clean_json(json.loads(json.dumps(o, default=json_default)))
    except (TypeError, ValueError):
        return str(o)


class Store:
    """SQLite + files under `root`; safe to call from any thread."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "sessions").mkdir(exist_ok=True)
        self.db_path = self.root / "primitex.sqlite3"
        self._lock = threading.RLock()
        self._conn = self._connect()
        self._conn.executescript(SCHEMA)
        self._local = threading.local()
        self.on_event: Callable[[str, Event], None] | None = None  # called after each committed append

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None, timeout=30)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=OFF")
        return conn

    def _reader(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None, timeout=30)
            self._local.conn = conn
        return conn

    def close(self) -> None:
        """Close the writer connection (readers close with their threads)."""
        with self._lock:
            self._conn.close()

    def session_dir(self, sid: str) -> Path:
        """The folder of a session's files."""
        return self.root / "sessions" / sid

    # ---- transactions ---------------------------------------------------------------------------------
    @contextmanager
    def transaction(self) -> Iterator[Tx]:
        """One write transaction; events appended inside are announced after the commit."""
        with self._lock:
            tx = Tx(self._conn)
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield tx
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")
        if self.on_event is not None:
            for sid, ev in tx.appended:
                self.on_event(sid, ev)

    # ---- reads ----------------------------------------------------------------------------------------
    def _q(self, sql: str, args: tuple = ()) -> list[tuple]:
        return self._reader().execute(sql, args).fetchall()

    def session_row(self, ref: str) -> dict[str, Any] | None:
        """A session by id or name: {id, name, created, fingerprint, doc}, or None."""
        rows = self._q("SELECT id, name, created, fingerprint, doc FROM sessions WHERE id = ? OR name = ? "
                       "ORDER BY id = ? DESC LIMIT 1", (ref, ref, ref))
        if not rows:
            return None
        i, n, c, fp, doc = rows[0]
        return {"id": i, "name": n, "created": c, "fingerprint": fp, "doc": json.loads(doc)}

    def session_ids(self) -> list[str]:
        """Every session id, newest first."""
        return [r[0] for r in self._q("SELECT id FROM sessions ORDER BY created DESC, id DESC")]

    def keys(self, sid: str) -> dict[int, dict[str, float]]:
        """The session's keys, {frame: params}."""
        return {f: json.loads(p) for f, p in self._q("SELECT frame, params FROM keys WHERE sid = ? ORDER BY frame",
                                                      (sid,))}

    def solves(self, sid: str) -> list[dict[str, Any]]:
        """Every solve of a session (newest first), as docs."""
        return [json.loads(d) for (d,) in self._q("SELECT doc FROM solves WHERE sid = ? ORDER BY id DESC", (sid,))]

    def solve(self, sid: str, solve_id: int) -> dict[str, Any] | None:
        """One solve doc, or None."""
        rows = self._q("SELECT doc FROM solves WHERE sid = ? AND id = ?", (sid, solve_id))
        return json.loads(rows[0][0]) if rows else None

    def active_solves(self) -> list[tuple[str, dict[str, Any]]]:
        """(sid, solve) of every queued or running solve, oldest first."""
        rows = self._q("SELECT sid, doc FROM solves WHERE state IN ('queued', 'running') ORDER BY json_extract(doc, "
                       "'$.created'), id")
        return [(s, json.loads(d)) for s, d in rows]

    def frames(self, sid: str) -> dict[int, tuple[dict[str, float], dict[str, Any], str, int]]:
        """Every solved frame: {frame: (params, stats, basis, solve id)}."""
        return {f: (json.loads(p), json.loads(s), b, int(v)) for f, p, s, b, v in
                self._q("SELECT frame, params, stats, basis, solve FROM frames WHERE sid = ? ORDER BY frame", (sid,))}

    def frame(self, sid: str, frame: int) -> tuple[dict[str, float], dict[str, Any]] | None:
        """One solved frame (params, stats), or None."""
        rows = self._q("SELECT params, stats FROM frames WHERE sid = ? AND frame = ?", (sid, frame))
        return (json.loads(rows[0][0]), json.loads(rows[0][1])) if rows else None

    def events_after(self, sid: str, after: int, limit: int = 1000) -> list[Event]:
        """Events with id > `after`, ascending, at most `limit`."""
        return [Event(i, t, tm, json.loads(d)) for i, t, tm, d in
                self._q("SELECT id, type, time, data FROM events WHERE sid = ? AND id > ? ORDER BY id LIMIT ?",
                        (sid, after, limit))]

    def last_event_id(self, sid: str) -> int:
        """The id of the session's latest event (0 when none)."""
        return int(self._q("SELECT COALESCE(MAX(id), 0) FROM events WHERE sid = ?", (sid,))[0][0])


class Tx:
    """Writes inside one transaction of the store."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.c = conn
        self.appended: list[tuple[str, Event]] = []

    def event(self, sid: str, type_: str, data: dict[str, Any], time: str | None = None) -> Event:
        """Append an event to the session's log with the next id."""
        (last,) = self.c.execute("SELECT COALESCE(MAX(id), 0) FROM events WHERE sid = ?", (sid,)).fetchone()
        ev = Event(int(last) + 1, type_, time or now_iso(), clean_json(data))
        self.c.execute("INSERT INTO events (sid, id, type, time, data) VALUES (?, ?, ?, ?, ?)",
                       (sid, ev.id, ev.type, ev.time, _dumps(ev.data)))
        self.appended.append((sid, ev))
        return ev

    def insert_session(self, sid: str, name: str, created: str, fingerprint: str, doc: dict[str, Any]) -> None:
        """Add a session row."""
        self.c.execute("INSERT INTO sessions (id, name, created, fingerprint, doc) VALUES (?, ?, ?, ?, ?)",
                       (sid, name, created, fingerprint, _dumps(doc)))

    def update_session_doc(self, sid: str, doc: dict[str, Any]) -> None:
        """Replace a session's doc."""
        self.c.execute("UPDATE sessions SET doc = ? WHERE id = ?", (_dumps(doc), sid))

    def delete_session(self, sid: str) -> None:
        """Remove a session and everything of it."""
        for table, col in (("sessions", "id"), ("keys", "sid"), ("solves", "sid"), ("frames", "sid"),
                           ("events", "sid")):
            self.c.execute(f"DELETE FROM {table} WHERE {col} = ?", (sid,))  # noqa: S608 - fixed table names

    def put_key(self, sid: str, frame: int, params: dict[str, float]) -> None:
        """Set a key."""
        self.c.execute("INSERT OR REPLACE INTO keys (sid, frame, params) VALUES (?, ?, ?)",
                       (sid, frame, _dumps(params)))

    def delete_key(self, sid: str, frame: int) -> bool:
        """Remove a key; False when there was none."""
        return self.c.execute("DELETE FROM keys WHERE sid = ? AND frame = ?", (sid, frame)).rowcount > 0

    def next_solve_id(self, sid: str) -> int:
        """The id the session's next solve gets."""
        (last,) = self.c.execute("SELECT COALESCE(MAX(id), 0) FROM solves WHERE sid = ?", (sid,)).fetchone()
        return int(last) + 1

    def put_solve(self, sid: str, doc: dict[str, Any]) -> None:
        """Insert or replace a solve doc."""
        self.c.execute("INSERT OR REPLACE INTO solves (sid, id, state, doc) VALUES (?, ?, ?, ?)",
                       (sid, int(doc["id"]), doc["state"], _dumps(doc)))

    def get_solve(self, sid: str, solve_id: int) -> dict[str, Any] | None:
        """A solve doc read inside the transaction."""
        row = self.c.execute("SELECT doc FROM solves WHERE sid = ? AND id = ?", (sid, solve_id)).fetchone()
        return json.loads(row[0]) if row else None

    def put_frame(self, sid: str, frame: int, params: dict[str, float], stats: dict[str, Any], solve: int,
                  basis: str) -> None:
        """Store a frame's solution (replacing an older one)."""
        self.c.execute("INSERT OR REPLACE INTO frames (sid, frame, params, stats, solve, basis) VALUES "
                       "(?, ?, ?, ?, ?, ?)", (sid, frame, _dumps(params), _dumps(clean_json(stats)), solve, basis))
