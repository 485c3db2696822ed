"""Numbered schema migrations. Append new ones; never edit an applied one.

A migration is SQL (statements separated by ';') or a function of the connection, for a step that needs Python
(run inside the migration's transaction).
"""

from __future__ import annotations

import json
import re
import sqlite3
from typing import Callable

from slackrl.experiments import experiment_config_hash

MIGRATIONS: list[tuple[int, str, str | Callable[[sqlite3.Connection], None]]] = [
    (
        1,
        "experiments, runs and episodes",
        """
        CREATE TABLE experiments (
            name TEXT PRIMARY KEY,
            description TEXT NOT NULL DEFAULT '',
            config TEXT NOT NULL,
            created_at TEXT NOT NULL,
            updated_at TEXT NOT NULL
        );
        CREATE TABLE runs (
            run_id INTEGER PRIMARY KEY,
            experiment TEXT NOT NULL REFERENCES experiments(name),
            task TEXT NOT NULL,
            method TEXT NOT NULL,
            seed INTEGER NOT NULL,
            config_hash TEXT NOT NULL,
            config TEXT NOT NULL,
            package_version TEXT NOT NULL,
            git_revision TEXT,
            status TEXT NOT NULL DEFAULT 'pending'
                CHECK (status IN ('pending', 'running', 'finished', 'failed', 'interrupted')),
            error TEXT,
            created_at TEXT NOT NULL,
            started_at TEXT,
            finished_at TEXT,
            checkpoint_path TEXT,
            checkpoint_episode INTEGER,
            policy_path TEXT,
            owner TEXT,
            heartbeat_at TEXT,
            UNIQUE (experiment, task, method, seed, config_hash)
        );
        CREATE INDEX runs_by_experiment ON runs(experiment, status);
        CREATE TABLE episodes (
            run_id INTEGER NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
            episode INTEGER NOT NULL,
            env_step INTEGER NOT NULL,
            episode_return REAL NOT NULL,
            length INTEGER NOT NULL,
            log_pi REAL,
            action_norm REAL,
            alpha REAL,
            delta REAL,
            critic_loss REAL,
            actor_loss REAL,
            alpha_loss REAL,
            delta_loss REAL,
            wall_time REAL NOT NULL,
            PRIMARY KEY (run_id, episode)
        ) WITHOUT ROWID;
        """,
    ),
    (
        2,
        "policy tests",
        """
        CREATE TABLE test_sets (
            test_set_id INTEGER PRIMARY KEY,
            run_id INTEGER NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
            kind TEXT NOT NULL CHECK (kind IN ('deterministic', 'perturbed')),
            p REAL NOT NULL,
            amplitude REAL NOT NULL,
            episodes INTEGER NOT NULL,
            created_at TEXT NOT NULL,
            UNIQUE (run_id, kind, p, amplitude, episodes)
        );
        CREATE TABLE test_episodes (
            test_set_id INTEGER NOT NULL REFERENCES test_sets(test_set_id) ON DELETE CASCADE,
            episode INTEGER NOT NULL,
            episode_return REAL NOT NULL,
            length INTEGER NOT NULL,
            action_norm REAL NOT NULL,
            PRIMARY KEY (test_set_id, episode)
        ) WITHOUT ROWID;
        """,
    ),
]

MIGRATIONS.append(
    (
        3,
        "run variants (ablations)",
        """
        ALTER TABLE runs ADD COLUMN variant TEXT NOT NULL DEFAULT ''
        """,
    )
)

MIGRATIONS.append(
    (
        4,
        "what each run's task is (action dimension, simulator) and the precision it trained in",
        """
        ALTER TABLE runs ADD COLUMN act_dim INTEGER;
        ALTER TABLE runs ADD COLUMN simulator TEXT;
        ALTER TABLE runs ADD COLUMN precision TEXT
        """,
    )
)

CONFIG_HISTORY = """
CREATE TABLE experiment_configs (
    config_id INTEGER PRIMARY KEY,
    experiment TEXT NOT NULL REFERENCES experiments(name),
    config_hash TEXT NOT NULL,
    config TEXT NOT NULL,
    created_at TEXT NOT NULL,
    trained_at TEXT NOT NULL,
    train_order INTEGER NOT NULL,
    UNIQUE (experiment, config_hash)
);
CREATE TABLE experiment_config_runs (
    config_id INTEGER NOT NULL REFERENCES experiment_configs(config_id) ON DELETE CASCADE,
    run_id INTEGER NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
    PRIMARY KEY (config_id, run_id)
) WITHOUT ROWID;
CREATE INDEX config_runs_by_run ON experiment_config_runs(run_id);
ALTER TABLE runs ADD COLUMN origin TEXT NOT NULL DEFAULT 'trained' CHECK (origin IN ('trained', 'imported'))
"""


def add_config_history(conn: sqlite3.Connection) -> None:
    """Every experiment's configs (until now only the last one was kept, in experiments.config) and their runs.

    The stored config becomes the first entry of its history, holding the newest run of each (task, method,
    seed, variant), as the report showed until now; older runs belong to no recorded config."""
    for statement in (s for s in CONFIG_HISTORY.split(";") if s.strip()):
        conn.execute(statement)
    rows = conn.execute("SELECT name, config, created_at, updated_at FROM experiments ORDER BY updated_at, name")
    for order, (name, config, created_at, updated_at) in enumerate(rows.fetchall(), start=1):
        latest = conn.execute(
            "SELECT run_id, config_hash FROM runs WHERE run_id IN (SELECT MAX(run_id) FROM runs WHERE experiment = ?"
            " GROUP BY task, method, seed, variant)", (name,)).fetchall()
        digest = experiment_config_hash(json.loads(config), [h for _, h in latest])
        cur = conn.execute(
            "INSERT INTO experiment_configs (experiment, config_hash, config, created_at, trained_at, train_order)"
            " VALUES (?, ?, ?, ?, ?, ?)", (name, digest, config, created_at, updated_at, order))
        conn.executemany("INSERT INTO experiment_config_runs (config_id, run_id) VALUES (?, ?)",
                         [(cur.lastrowid, run_id) for run_id, _ in latest])


MIGRATIONS.append((5, "experiment config history; imported runs", add_config_history))
MIGRATIONS.append(
    (
        6,
        "test sets record their perturbation's squash; test episodes their mean ln π",
        # SQLite cannot widen a UNIQUE constraint in place: both tables are rebuilt, rows copied over (the
        # perturbed sets stored before this migration were all squashed with tanh), then renamed into place.
        """
        CREATE TABLE test_sets_v6 (
            test_set_id INTEGER PRIMARY KEY,
            run_id INTEGER NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
            kind TEXT NOT NULL CHECK (kind IN ('deterministic', 'perturbed')),
            p REAL NOT NULL,
            amplitude REAL NOT NULL,
            episodes INTEGER NOT NULL,
            created_at TEXT NOT NULL,
            perturb_squash TEXT NOT NULL DEFAULT '',
            UNIQUE (run_id, kind, p, amplitude, episodes, perturb_squash)
        );
        INSERT INTO test_sets_v6 (test_set_id, run_id, kind, p, amplitude, episodes, created_at, perturb_squash)
            SELECT test_set_id, run_id, kind, p, amplitude, episodes, created_at,
                   CASE kind WHEN 'perturbed' THEN 'tanh' ELSE '' END FROM test_sets;
        CREATE TABLE test_episodes_v6 (
            test_set_id INTEGER NOT NULL REFERENCES test_sets_v6(test_set_id) ON DELETE CASCADE,
            episode INTEGER NOT NULL,
            episode_return REAL NOT NULL,
            length INTEGER NOT NULL,
            action_norm REAL NOT NULL,
            log_pi REAL,
            PRIMARY KEY (test_set_id, episode)
        ) WITHOUT ROWID;
        INSERT INTO test_episodes_v6 (test_set_id, episode, episode_return, length, action_norm)
            SELECT test_set_id, episode, episode_return, length, action_norm FROM test_episodes;
        DROP TABLE test_episodes;
        DROP TABLE test_sets;
        ALTER TABLE test_sets_v6 RENAME TO test_sets;
        ALTER TABLE test_episodes_v6 RENAME TO test_episodes
        """,
    )
)

MIGRATIONS.append(
    (
        7,
        "where each run trained last: the Ray node id, or the host name off Ray",
        """
        ALTER TABLE runs ADD COLUMN node TEXT
        """,
    )
)

MIGRATIONS.append(
    (
        8,
        "discrete actions: each run's action space, and the policy's entropy in each test episode",
        """
        ALTER TABLE runs ADD COLUMN action_space TEXT;
        ALTER TABLE test_episodes ADD COLUMN entropy REAL
        """,
    )
)

TEST_CONDITION_TABLES = """
CREATE TABLE test_metrics (
    test_set_id INTEGER NOT NULL REFERENCES test_sets(test_set_id) ON DELETE CASCADE,
    episode INTEGER NOT NULL,
    name TEXT NOT NULL,
    value REAL,
    PRIMARY KEY (test_set_id, episode, name)
) WITHOUT ROWID;
CREATE TABLE test_traces (
    test_set_id INTEGER NOT NULL REFERENCES test_sets(test_set_id) ON DELETE CASCADE,
    episode INTEGER NOT NULL,
    name TEXT NOT NULL,
    step INTEGER NOT NULL,
    value REAL,
    PRIMARY KEY (test_set_id, episode, name, step)
) WITHOUT ROWID
"""
STANDARD_KINDS_CHECK = re.compile(r"CHECK\s*\(\s*kind\s+IN\s*\([^)]*\)\s*\)", re.IGNORECASE)


def _renamed(sql: str, table: str, new_name: str) -> str:
    """A table's stored CREATE TABLE statement, creating ``new_name`` instead (SQLite stores a renamed table's
    name quoted)."""
    head = re.compile(rf'^CREATE TABLE\s+"?{table}"?', re.IGNORECASE)
    if not head.match(sql):
        raise sqlite3.DatabaseError(f"unexpected definition of table {table}: {sql[:60]}")
    return head.sub(f"CREATE TABLE {new_name}", sql, count=1)


def add_test_conditions(conn: sqlite3.Connection) -> None:
    """Named test conditions as test kinds; per-episode test metrics and per-step test traces.

    SQLite cannot drop a CHECK constraint in place, so test_sets (whose kind was 'deterministic' or 'perturbed')
    and test_episodes (whose foreign key names test_sets) are rebuilt from their own stored definitions, which
    keeps every column earlier migrations gave them; rows are copied by column name, the old tables dropped
    (children first, so no cascade deletes a row) and the new ones renamed into place, which carries the foreign
    key along."""
    stored = dict(conn.execute("SELECT name, sql FROM sqlite_master WHERE type = 'table' AND"
                               " name IN ('test_sets', 'test_episodes')").fetchall())
    indexes = [sql for (sql,) in conn.execute("SELECT sql FROM sqlite_master WHERE type = 'index' AND sql IS NOT NULL"
                                              " AND tbl_name IN ('test_sets', 'test_episodes')")]
    sets_sql, n = STANDARD_KINDS_CHECK.subn("CHECK (kind <> '')", _renamed(stored["test_sets"], "test_sets",
                                                                            "test_sets_new"))
    if n != 1:
        raise sqlite3.DatabaseError("test_sets has no CHECK on its kinds to widen")
    episodes_sql = re.sub(r'REFERENCES\s+"?test_sets"?\s*\(', "REFERENCES test_sets_new(",
                          _renamed(stored["test_episodes"], "test_episodes", "test_episodes_new"))
    conn.execute(sets_sql)
    conn.execute(episodes_sql)
    for table in ("test_sets", "test_episodes"):
        columns = ", ".join(f'"{row[1]}"' for row in conn.execute(f"PRAGMA table_info({table})"))
        conn.execute(f"INSERT INTO {table}_new ({columns}) SELECT {columns} FROM {table}")
    conn.execute("DROP TABLE test_episodes")
    conn.execute("DROP TABLE test_sets")
    conn.execute("ALTER TABLE test_sets_new RENAME TO test_sets")
    conn.execute("ALTER TABLE test_episodes_new RENAME TO test_episodes")
    for sql in indexes:
        conn.execute(sql)
    for statement in (s for s in TEST_CONDITION_TABLES.split(";") if s.strip()):
        conn.execute(statement)


MIGRATIONS.append((9, "named test conditions as test kinds; per-episode test metrics and per-step test traces",
                   add_test_conditions))

MIGRATIONS.append(
    (
        10,
        "the degrees of freedom ν of AdaTerm and of the AT-/CAT-soft target rule per training episode; the mean ln π"
        " of actions sampled from the policy in each test episode",
        """
        ALTER TABLE episodes ADD COLUMN nu_optimizer REAL;
        ALTER TABLE episodes ADD COLUMN nu_target REAL;
        ALTER TABLE test_episodes ADD COLUMN sampled_log_pi REAL
        """,
    )
)

LATEST_VERSION = MIGRATIONS[-1][0]
