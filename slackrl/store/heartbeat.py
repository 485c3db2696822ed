"""The owner heartbeat: a driver marks the runs it trains as alive on a timer, however long an episode takes.

Another driver (on another host, where the owner's pid cannot be checked) takes a running run over only once its
heartbeat is stale (:data:`STALE_HEARTBEAT`); a slow episode must not look like a dead driver.
"""

from __future__ import annotations

import datetime as dt
import socket
import sqlite3
import threading
from pathlib import Path

from slackrl.files.processes import pid_alive
from slackrl.store.db import atomic, connect, now

HEARTBEAT_EVERY = 60.0
"""Seconds between two refreshes (a fifteenth of the time after which a heartbeat counts as stale)."""
STALE_HEARTBEAT = dt.timedelta(minutes=15)
"""A heartbeat older than this marks its driver gone (when its pid cannot be checked): a running run whose driver is
on another host and has not beaten for this long counts as abandoned."""


def owner_alive(owner: str | None, heartbeat_at: str | None) -> bool:
    """Whether the driver that claimed a run still exists (same host: its pid; elsewhere: a fresh heartbeat)."""
    if not owner:
        return False
    host, _, pid = owner.rpartition(":")
    if host == socket.gethostname() and pid.isdigit():
        return pid_alive(int(pid))
    if heartbeat_at is None:
        return False
    try:
        return dt.datetime.now(dt.timezone.utc) - dt.datetime.fromisoformat(heartbeat_at) < STALE_HEARTBEAT
    except (TypeError, ValueError):  # not a time
        return False


def beat(conn: sqlite3.Connection, owner: str) -> int:
    """Stamp every running run of ``owner`` with the current time; how many."""
    with atomic(conn):
        return int(conn.execute("UPDATE runs SET heartbeat_at = ? WHERE owner = ? AND status = 'running'",
                                (now(), owner)).rowcount)


class Heartbeat:
    """A daemon thread with its own connection that calls :func:`beat` every ``interval`` seconds until stopped
    (a context manager: ``with Heartbeat(db, owner): ...``)."""

    def __init__(self, db: str | Path, owner: str, interval: float = HEARTBEAT_EVERY) -> None:
        self.db, self.owner, self.interval = str(db), owner, interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="slackrl-heartbeat")

    def _run(self) -> None:
        conn = connect(self.db)
        try:
            while not self._stop.wait(self.interval):
                try:
                    beat(conn, self.owner)
                except sqlite3.Error:  # the database stayed locked past the busy timeout: the next beat tries again
                    pass
        finally:
            conn.close()

    def __enter__(self) -> "Heartbeat":
        if self.db != ":memory:":  # another connection would open another, empty in-memory database
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=30)
