"""What the store's callers hold of a database without importing sqlite3: a path or an open connection."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import TypeAlias

Database: TypeAlias = str | Path | sqlite3.Connection
"""A database: its file (or ':memory:'), or a connection already open."""
DatabaseError = sqlite3.Error
"""Any error SQLite raises that the store did not turn into a :class:`~slackrl.errors.StoreError`."""


def is_connection(db: object) -> bool:
    """Whether ``db`` is an open connection (not a path)."""
    return isinstance(db, sqlite3.Connection)
