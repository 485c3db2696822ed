"""Opening the database (WAL, migrations, clear errors) and the one transaction helper, ``atomic()``."""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import sqlite3
import time
import urllib.parse
from pathlib import Path
from typing import Iterator

from slackrl.errors import DatabasePathError, StoreError
from slackrl.store.schema import LATEST_VERSION, MIGRATIONS


def now() -> str:
    """UTC timestamp in ISO 8601, the store's time format."""
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


@contextlib.contextmanager
def atomic(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """One transaction (BEGIN IMMEDIATE … COMMIT, ROLLBACK on error); nested calls become savepoints."""
    if conn.in_transaction:
        name = f"sp_{id(conn)}_{dt.datetime.now().timestamp():.0f}".replace(".", "_")
        conn.execute(f"SAVEPOINT {name}")
        try:
            yield conn
        except BaseException:
            conn.execute(f"ROLLBACK TO {name}")
            conn.execute(f"RELEASE {name}")
            raise
        conn.execute(f"RELEASE {name}")
        return
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")


def schema_version(conn: sqlite3.Connection) -> int:
    """The highest applied migration (0 for an empty database)."""
    has = conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='schema_migrations'").fetchone()
    if not has:
        return 0
    return int(conn.execute("SELECT COALESCE(MAX(version), 0) FROM schema_migrations").fetchone()[0])


def migrate(conn: sqlite3.Connection, label: str) -> None:
    """Apply every migration newer than the database's version, each in its own transaction."""
    version = schema_version(conn)
    if version > LATEST_VERSION:
        raise StoreError(
            f"{label} has schema version {version}, newer than this slackrl knows ({LATEST_VERSION}): upgrade slackrl"
        )
    if version == 0:
        with atomic(conn):
            conn.execute(
                "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, name TEXT NOT NULL,"
                " applied_at TEXT NOT NULL)"
            )
    for number, name, sql in MIGRATIONS:
        if number <= version:
            continue
        with atomic(conn):  # BEGIN IMMEDIATE: two processes opening a new database migrate one after the other
            if schema_version(conn) >= number:
                continue  # the other process applied it while we waited for the lock
            if callable(sql):
                sql(conn)
            else:
                for statement in (s for s in sql.split(";") if s.strip()):
                    conn.execute(statement)
            conn.execute("INSERT INTO schema_migrations VALUES (?, ?, ?)", (number, name, now()))


def read_only_uri(path: str) -> str:
    """The ``file:`` URI that opens ``path`` read-only: the path percent-quoted ('#', '?' and '%' are part of a file
    name, not of the URI), and ``immutable=1`` on a read-only filesystem, where SQLite could not create the WAL's
    shared-memory file (nothing can change the database there)."""
    absolute = os.path.abspath(path)
    uri = f"file:{urllib.parse.quote(absolute)}?mode=ro"
    try:
        if os.statvfs(os.path.dirname(absolute)).f_flag & os.ST_RDONLY:
            uri += "&immutable=1"
    except OSError:
        pass
    return uri


def _foreign(conn: sqlite3.Connection) -> bool:
    """Whether the database holds tables but no slackrl schema (another application's database)."""
    tables = {name for (name,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    return bool(tables - {"sqlite_sequence"}) and "schema_migrations" not in tables


def _open(path: str, label: str, readonly: bool) -> sqlite3.Connection:
    try:
        if readonly and path != ":memory:":
            conn = sqlite3.connect(read_only_uri(path), uri=True, timeout=30, isolation_level=None)
        else:
            conn = sqlite3.connect(path, timeout=30, isolation_level=None)
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA busy_timeout = 30000")
        conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        if not readonly and _foreign(conn):
            conn.close()
            raise DatabasePathError(f"{label} is not a slackrl database (it has tables and no slackrl schema):"
                                    " left unchanged; pass --db a slackrl database or a new file")
        if not readonly and path != ":memory:":
            _enable_wal(conn)
            conn.execute("PRAGMA synchronous = NORMAL")
    except sqlite3.DatabaseError as exc:
        text = str(exc)
        if "not a database" in text or "malformed" in text:
            raise StoreError(f"{label} is not an SQLite database (or is corrupt): {text}") from None
        if "readonly" in text or "read-only" in text or "unable to open" in text:
            raise StoreError(f"{label} cannot be opened for writing: {text}") from None
        raise StoreError(f"{label}: {text}") from None
    return conn


def _enable_wal(conn: sqlite3.Connection, timeout_s: float = 30.0) -> None:
    """Switch the file to WAL, retrying while another connection holds it: SQLite answers a journal-mode change that
    meets a lock with "database is locked" at once, without calling the busy handler (several drivers opening
    one new database at the same moment meet this)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            conn.execute("PRAGMA journal_mode = WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def _probe_writable(conn: sqlite3.Connection) -> None:
    """Fail now, not mid-sweep, when the file cannot be written (SQLite opens such files read-only silently)."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        conn.execute("INSERT INTO schema_migrations VALUES (-1, 'write probe', '')")
    finally:
        conn.execute("ROLLBACK")


def connect(path: str | Path = "results/slackrl.db") -> sqlite3.Connection:
    """Open (creating if needed) a database for writing, migrated to the latest schema."""
    path = str(path)
    label = f"database {path}"
    if path != ":memory:":
        parent = Path(path).parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DatabasePathError(f"{label}: cannot create folder {parent}: {exc.strerror}") from None
        if Path(path).is_dir():
            raise DatabasePathError(f"{label} is a folder, not a file")
    conn = _open(path, label, readonly=False)
    try:
        migrate(conn, label)
        _probe_writable(conn)
    except sqlite3.OperationalError as exc:
        conn.close()
        if "readonly" in str(exc) or "read-only" in str(exc):
            raise StoreError(f"{label} is read-only: cannot write to it") from None
        raise StoreError(f"{label}: {exc}") from None
    except StoreError:
        conn.close()
        raise
    return conn


def open_existing(path: str | Path | sqlite3.Connection) -> sqlite3.Connection:
    """Open an existing database read-only for queries; StoreError if it is missing, foreign or too new."""
    if isinstance(path, sqlite3.Connection):
        return path
    path = str(path)
    label = f"database {path}"
    if path != ":memory:" and not Path(path).is_file():
        raise DatabasePathError(f"{label} does not exist (train something first, or pass --db PATH)")
    conn = _open(path, label, readonly=True)
    version = schema_version(conn)
    if version == 0:
        conn.close()
        raise StoreError(f"{label} is not a slackrl database (no schema_migrations table)")
    if version > LATEST_VERSION:
        conn.close()
        raise StoreError(f"{label} has schema version {version}, newer than this slackrl knows ({LATEST_VERSION}): upgrade slackrl")
    if version < LATEST_VERSION:  # an older slackrl's database: bring it up to date first
        conn.close()
        connect(path).close()
        conn = _open(path, label, readonly=True)
    return conn
