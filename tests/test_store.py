"""The store: migrations recorded, atomic() rolls back, the writer's records, the read API's columns."""

from __future__ import annotations

import math
import sqlite3

import pytest

from slackrl import results
from slackrl.errors import ConfigError, StoreError
from slackrl.experiments import Budget, Experiment
from slackrl.records import CheckpointSaved, EpisodeEnded, RunFailed, RunFinished, RunStarted
from slackrl.store import StoreWriter, atomic, connect
from slackrl.store.continuation import shorter_budget
from slackrl.store.db import migrate
from slackrl.store.schema import LATEST_VERSION, MIGRATIONS


def _experiment() -> Experiment:
    return Experiment("x", ("Pendulum-v1",), ("sac", "slack"), (0, 1), Budget("steps", 100))


def _episode(i: int, ret: float = -1.0) -> dict:
    return dict(episode=i, env_step=10 * (i + 1), episode_return=ret, length=10, log_pi=math.nan, action_norm=0.3,
                alpha=1.0, delta=math.nan, critic_loss=1.0, actor_loss=2.0, alpha_loss=0.1, delta_loss=math.nan,
                wall_time=0.5 * i)


def test_migrations_are_numbered_and_recorded(tmp_path):
    db = tmp_path / "s.db"
    conn = connect(db)
    versions = [row[0] for row in conn.execute("SELECT version FROM schema_migrations ORDER BY version")]
    numbers = [number for number, _, _ in MIGRATIONS]
    assert numbers == sorted(set(numbers)) and numbers[-1] == LATEST_VERSION  # increasing, none twice
    assert versions == numbers
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()
    connect(db).close()  # reopening applies nothing twice
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT COUNT(*) FROM schema_migrations").fetchone()[0] == len(MIGRATIONS)


def test_atomic_rolls_back_on_error():
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    writer.register(_experiment(), _experiment().runs())
    with pytest.raises(RuntimeError):
        with atomic(conn):
            conn.execute("DELETE FROM runs")
            raise RuntimeError("boom")
    assert conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 4
    with pytest.raises(RuntimeError):  # nested: the inner savepoint rolls back alone
        with atomic(conn):
            conn.execute("UPDATE runs SET status = 'failed' WHERE run_id = 1")
            with atomic(conn):
                conn.execute("DELETE FROM runs")
                raise RuntimeError("inner")
    assert conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 4
    assert conn.execute("SELECT status FROM runs WHERE run_id = 1").fetchone()[0] == "pending"


def test_register_is_idempotent_and_records_flow_into_the_read_api():
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    first = writer.register(_experiment(), _experiment().runs())
    second = writer.register(_experiment(), _experiment().runs())
    assert [r.run_id for r in first] == [r.run_id for r in second] == [1, 2, 3, 4]
    writer.write([RunStarted(1), *[EpisodeEnded(1, **_episode(i)) for i in range(3)]])
    writer.write([CheckpointSaved(1, path="/nonexistent/ck.pt", episode=2)])
    # a resume from the checkpoint at episode 2 replaces the rows from episode 2 on
    writer.write([RunStarted(1, resumed_from_episode=2, checkpoint="/nonexistent/ck.pt"),
                  EpisodeEnded(1, **_episode(2, -5.0)), RunFinished(1, policy_path="p.pt")])
    writer.write([RunFailed(1, error="late")])  # never turns a finished run into a failed one
    runs = results.runs(conn)
    assert list(runs.columns[:10]) == ["run_id", "experiment", "task", "method", "seed", "status", "config",
                                       "started_at", "finished_at", "error"]
    row = runs.set_index("run_id").loc[1]
    assert row.status == "finished" and row.policy_path == "p.pt" and row.checkpoint_path is None
    eps = results.episodes(conn)
    assert list(eps.columns[:14]) == ["run_id", "experiment", "task", "method", "seed", "episode", "env_step",
                                      "episode_return", "length", "log_pi", "action_norm", "alpha", "delta", "wall_time"]
    assert list(eps.episode) == [0, 1, 2] and list(eps.episode_return) == [-1.0, -1.0, -5.0]
    assert math.isnan(eps.log_pi[0])  # NaN round-trips as NULL → NaN
    writer.add_test_set(1, "deterministic", 0.0, 0.0, [(3.0, 10, 0.5), (4.0, 10, 0.25)])
    assert writer.has_test_set(1, "deterministic", 0.0, 0.0, 2)
    tests = results.tests(conn)
    assert list(tests.columns[:12]) == ["run_id", "experiment", "task", "method", "seed", "kind", "p", "amplitude",
                                        "episode", "episode_return", "length", "action_norm"]
    assert list(tests.episode_return) == [3.0, 4.0]


def test_episodes_carry_the_variant_of_their_run():
    """The report labels the curves of an experiment with variants method:variant, from the episodes' variant."""
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    experiment = Experiment("v", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 100),
                            variants={"a": {"lr": 1e-3}, "b": {"lr": 1e-4}})
    rows = writer.register(experiment, experiment.runs())
    writer.write([EpisodeEnded(r.run_id, **_episode(0)) for r in rows])
    eps = results.episodes(conn, "v")
    assert dict(zip(eps.run_id, eps.variant)) == {r.run_id: r.spec.variant for r in rows} == {1: "a", 2: "b"}


def test_latest_only_keeps_the_newest_config():
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    old = _experiment()
    writer.register(old, old.runs())
    new = Experiment("x", ("Pendulum-v1",), ("sac", "slack"), (0, 1), Budget("steps", 200))
    writer.register(new, new.runs())
    assert len(results.runs(conn, "x")) == 8
    latest = results.runs(conn, "x", latest_only=True)
    assert len(latest) == 4 and all(c["budget"]["amount"] == 200 for c in latest.config)


def test_open_errors(tmp_path):
    with pytest.raises(StoreError, match="does not exist"):
        results.runs(tmp_path / "missing.db")
    folder = tmp_path / "dir.db"
    folder.mkdir()
    with pytest.raises(StoreError, match="is a folder"):
        connect(folder)


@pytest.mark.parametrize("attempt", range(30))
def test_concurrent_first_opens_migrate_once(tmp_path, attempt):
    """Four drivers creating the same new database at once: one migrates, the others wait and find it done. Each
    attempt is a race; SQLite answers a switch to WAL that meets another connection "database is locked" at once,
    without its busy handler (about one attempt in sixteen here until the open retried it)."""
    import threading

    db = tmp_path / "new.db"
    barrier, errors = threading.Barrier(4), []

    def open_it():
        barrier.wait()
        try:
            connect(db).close()
        except Exception as exc:  # noqa: BLE001 - the assertion below reports it
            errors.append(exc)

    threads = [threading.Thread(target=open_it) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    conn = sqlite3.connect(db)
    assert [r[0] for r in conn.execute("SELECT version FROM schema_migrations ORDER BY version")] == [
        number for number, _, _ in MIGRATIONS]


def test_config_history_follows_the_config_trained_last():
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    a = _experiment()
    b = Experiment("x", ("Pendulum-v1",), ("sac", "slack"), (0, 1), Budget("steps", 50))  # a smoke override
    for experiment in (a, b, a):
        writer.register(experiment, experiment.runs())
    history = results.configs(conn, "x")
    assert list(history.config_hash) == [a.config_hash, b.config_hash] and list(history.runs) == [4, 4]
    assert list(history.latest) == [True, False]  # a was trained last, though b's runs have the higher ids
    assert list(results.runs(conn, "x", latest_only=True).run_id) == [1, 2, 3, 4]
    assert list(results.runs(conn, "x", config_hash=b.config_hash[:5]).run_id) == [5, 6, 7, 8]
    assert results.experiments(conn).config[0]["budget"]["amount"] == 100
    links = results.config_runs(conn, "x")
    assert len(links) == 8 and set(links.config_hash) == {a.config_hash, b.config_hash}
    with pytest.raises(ConfigError, match="no such config"):
        results.runs(conn, "x", config_hash="zzzz")


def test_migration_5_starts_the_history_with_the_stored_config_and_its_newest_runs(tmp_path):
    """A database written before config history (schema 4): its stored config holds the newest run of each
    (task, method, seed), what the report used to show; reregistering that config finds it, not a new one."""
    import json

    from slackrl.store.schema import MIGRATIONS

    path = tmp_path / "v4.db"
    raw = sqlite3.connect(path)
    raw.execute("CREATE TABLE schema_migrations (version INTEGER PRIMARY KEY, name TEXT NOT NULL, applied_at TEXT NOT NULL)")
    for number, name, sql in MIGRATIONS[:4]:
        raw.executescript(sql)
        raw.execute("INSERT INTO schema_migrations VALUES (?, ?, 'then')", (number, name))
    old = Experiment("x", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 50))
    new = Experiment("x", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 100))
    raw.execute("INSERT INTO experiments VALUES ('x', '', ?, 'then', 'then')", (json.dumps(new.resolved()),))
    for spec in (*old.runs(), *new.runs()):
        raw.execute("INSERT INTO runs (experiment, task, method, seed, config_hash, config, package_version, status,"
                    " created_at) VALUES ('x', ?, ?, ?, ?, ?, '0', 'finished', 'then')",
                    (spec.task, spec.method, spec.seed, spec.config_hash, json.dumps(spec.resolved())))
    raw.commit()
    raw.close()
    conn = connect(path)
    history = results.configs(conn, "x")
    assert list(history.config_hash) == [new.config_hash] and list(history.runs) == [1]
    assert list(results.runs(conn, "x", latest_only=True).run_id) == [2]
    assert list(results.runs(conn, "x").origin) == ["trained", "trained"]
    StoreWriter(conn).register(new, new.runs())
    assert len(results.configs(conn, "x")) == 1


def test_migration_6_keeps_every_test_row_and_records_the_perturbation_squash(tmp_path):
    """A database made before test sets recorded their squash: rows survive, perturbed sets read 'tanh'."""
    from slackrl.store.schema import MIGRATIONS

    db = tmp_path / "v4.db"
    old = sqlite3.connect(db, isolation_level=None)
    old.execute("CREATE TABLE schema_migrations (version INTEGER PRIMARY KEY, name TEXT NOT NULL, applied_at TEXT NOT NULL)")
    for number, name, sql in MIGRATIONS[:4]:
        for statement in (s for s in sql.split(";") if s.strip()):
            old.execute(statement)
        old.execute("INSERT INTO schema_migrations VALUES (?, ?, '')", (number, name))
    old.execute("INSERT INTO experiments VALUES ('x', '', '{}', 'then', 'then')")
    old.execute("INSERT INTO runs (run_id, experiment, task, method, seed, config_hash, config, package_version,"
                " created_at) VALUES (1, 'x', 'Pendulum-v1', 'sac', 0, 'h', '{}', '0', 'then')")
    old.execute("INSERT INTO test_sets VALUES (1, 1, 'deterministic', 0, 0, 2, 'then')")
    old.execute("INSERT INTO test_sets VALUES (2, 1, 'perturbed', 0.2, 0.2, 2, 'then')")
    old.executemany("INSERT INTO test_episodes VALUES (?, ?, ?, 10, 0.5)", [(1, 0, 3.0), (1, 1, 4.0), (2, 0, 1.0), (2, 1, 2.0)])
    old.close()

    conn = connect(db)  # migrates to 6
    tests = results.tests(conn)
    assert list(tests.episode_return) == [3.0, 4.0, 1.0, 2.0]
    assert list(tests.perturb_squash) == ["", "", "tanh", "tanh"] and tests.log_pi.isna().all()
    writer = StoreWriter(conn)
    assert writer.has_test_set(1, "perturbed", 0.2, 0.2, 2, "tanh")
    # a squareplus-perturbed set of the same run and settings is a new test set now
    writer.add_test_set(1, "perturbed", 0.2, 0.2, [(5.0, 10, 0.4, 1.5), (6.0, 10, 0.3, 2.5)], "squareplus")
    assert list(results.tests(conn).query("perturb_squash == 'squareplus'").log_pi) == [1.5, 2.5]
    assert conn.execute("PRAGMA foreign_key_check").fetchall() == []
    conn.execute("DELETE FROM runs WHERE run_id = 1")  # the cascade still reaches the rebuilt tables
    assert conn.execute("SELECT COUNT(*) FROM test_episodes").fetchone()[0] == 0


def test_the_test_conditions_migration_keeps_every_stored_test_and_column(tmp_path, monkeypatch):
    """A database at the version before named test conditions (every migration numbered below it applied): its
    test sets and episodes survive the rebuild of their tables with every column, including the perturbation's
    squash, ln π and a column a migration between added; a condition can then be a test kind, with metrics and
    traces that the run's deletion takes along."""
    import slackrl.store.db as store_db

    (number,) = [n for n, name, _ in MIGRATIONS if name.startswith("named test conditions")]
    before = [m for m in MIGRATIONS if m[0] < number]
    db = tmp_path / "old.db"
    conn = sqlite3.connect(db, isolation_level=None)
    conn.execute("PRAGMA foreign_keys = ON")
    monkeypatch.setattr(store_db, "MIGRATIONS", before)
    monkeypatch.setattr(store_db, "LATEST_VERSION", before[-1][0])
    migrate(conn, "old")
    StoreWriter(conn).register(_experiment(), _experiment().runs())
    conn.execute("ALTER TABLE test_episodes ADD COLUMN extra REAL")  # as a later migration might have added
    conn.execute("INSERT INTO test_sets (run_id, kind, p, amplitude, episodes, created_at, perturb_squash) VALUES"
                 " (1, 'deterministic', 0, 0, 2, 'then', ''), (2, 'perturbed', 0.2, 0.2, 1, 'then', 'squareplus')")
    conn.execute("INSERT INTO test_episodes (test_set_id, episode, episode_return, length, action_norm, log_pi, extra)"
                 " VALUES (1, 0, 3.0, 10, 0.5, 1.5, 7.0), (1, 1, 4.0, 10, 0.25, NULL, 8.0), (2, 0, -1.0, 9, 0.1, 2.5, 9.0)")
    with pytest.raises(sqlite3.IntegrityError):  # before: only the two standard kinds
        conn.execute("INSERT INTO test_sets (run_id, kind, p, amplitude, episodes, created_at) VALUES"
                     " (1, 'vanilla', 0, 0, 1, 'then')")
    conn.close()
    monkeypatch.undo()

    conn = connect(db)
    assert conn.execute("SELECT MAX(version) FROM schema_migrations").fetchone()[0] == LATEST_VERSION
    tests = results.tests(conn)
    assert list(tests.episode_return) == [3.0, 4.0, -1.0] and list(tests.kind) == ["deterministic"] * 2 + ["perturbed"]
    assert list(tests.perturb_squash) == ["", "", "squareplus"] and list(tests.length) == [10, 10, 9]
    assert tests.log_pi.tolist()[::2] == [1.5, 2.5] and math.isnan(tests.log_pi[1])
    assert [r[0] for r in conn.execute("SELECT extra FROM test_episodes ORDER BY test_set_id, episode")] == [7.0, 8.0, 9.0]
    assert "tracking_error" not in tests.columns  # no metrics stored yet: no metric columns
    writer = StoreWriter(conn)
    assert writer.has_test_set(2, "perturbed", 0.2, 0.2, 1, "squareplus")
    new = writer.add_test_set(1, "vanilla", 0.0, 0.0, [(5.0, 10, 0.3, 1.0)], "", [{"effort": 2.5}],
                              {0: {"tracking_error": [0.01, 0.02]}})
    assert new == 3
    tests = results.tests(conn)
    assert tests.loc[tests.kind == "vanilla", ["effort", "log_pi"]].values.tolist() == [[2.5, 1.0]]
    assert tests.effort.isna().sum() == 3 and list(tests.columns[-2:]) == ["test_set_id", "variant"]
    assert results.traces(conn).value.tolist() == [0.01, 0.02]
    with pytest.raises(sqlite3.IntegrityError):
        conn.execute("INSERT INTO test_sets (run_id, kind, p, amplitude, episodes, created_at) VALUES"
                     " (1, '', 0, 0, 1, 'now')")
    with pytest.raises(sqlite3.IntegrityError):  # still one test set per (run, kind, settings, squash)
        conn.execute("INSERT INTO test_sets (run_id, kind, p, amplitude, episodes, created_at, perturb_squash)"
                     " VALUES (2, 'perturbed', 0.2, 0.2, 1, 'now', 'squareplus')")
    assert conn.execute("PRAGMA foreign_key_check").fetchall() == []
    conn.execute("DELETE FROM runs WHERE run_id = 1")  # the cascade reaches every table of a run's tests
    counts = {t: conn.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
              for t in ("test_sets", "test_episodes", "test_metrics", "test_traces")}
    assert counts == {"test_sets": 1, "test_episodes": 1, "test_metrics": 0, "test_traces": 0}
    conn.close()


def test_which_finished_run_a_longer_budget_continues():
    def config(unit: str = "episodes", amount: int = 60, lr: float = 3e-4, test_episodes: int = 10) -> dict:
        return {"task": "ImpedanceM", "method": "sac", "seed": 0, "budget": {"unit": unit, "amount": amount},
                "train": {"lr": lr}, "test": {"episodes": test_episodes}}

    assert shorter_budget(config(amount=120), config(amount=60)) == 60
    assert shorter_budget(config(amount=120), config(amount=60, test_episodes=3)) == 60  # tests shape no training
    assert shorter_budget(config(amount=120), config(amount=60, lr=1e-3)) is None  # another training
    assert shorter_budget(config(amount=60), config(amount=60)) is None  # the same budget: the same run
    assert shorter_budget(config(amount=60), config(amount=120)) is None  # a longer one cannot be cut back
    assert shorter_budget(config("steps", 2000), config("steps", 1000)) is None  # a step budget ends mid-episode
    assert shorter_budget(config(amount=120), {**config(amount=60), "variant": "adam"}) is None
