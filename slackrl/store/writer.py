"""The single writer: registers runs and applies trainer records to the database.

Only the driver process holds a StoreWriter; workers only emit the records of :mod:`slackrl.records`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import sqlite3
import subprocess
import warnings
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from slackrl import __version__
from slackrl.errors import SlackrlError, SlackrlWarning
from slackrl.experiments import Experiment, RunSpec, config_hash
from slackrl.files.artifacts import owned_by_run, policy_path, run_checkpoints
from slackrl.files.atomic import write_atomic
from slackrl.records import (
    RECORD_TYPES,
    CheckpointSaved,
    EpisodeEnded,
    RunFailed,
    RunFinished,
    RunInterrupted,
    RunRecord,
    RunStarted,
    TaskFacts,
    TestFailed,
    TestSetDone,
)
from slackrl.store.continuation import shorter_budget
from slackrl.store.db import atomic, now
from slackrl.store.heartbeat import owner_alive

EPISODE_COLUMNS = (
    "episode", "env_step", "episode_return", "length", "log_pi", "action_norm", "alpha", "delta",
    "critic_loss", "actor_loss", "alpha_loss", "delta_loss", "wall_time", "nu_optimizer", "nu_target",
)


@cache
def git_revision() -> str | None:
    """The source tree's git commit (with '+dirty' when it has local changes), or None outside git."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def owner_id() -> str:
    """Identifies the driver process that claims runs: host:pid."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass(frozen=True)
class RunRow:
    """A registered run as the scheduler needs it."""

    run_id: int
    spec: RunSpec
    status: str
    checkpoint_path: str | None
    checkpoint_episode: int | None


@dataclass(frozen=True)
class Claim:
    """What :meth:`StoreWriter.claim` took, and why it left the other runs."""

    runs: list[RunRow]
    """The runs now owned by the claiming driver (status 'running')."""
    skipped_finished: int = 0
    skipped_failed: int = 0
    """Failed runs, left without ``retry_failed``."""
    busy_elsewhere: int = 0
    """Runs a live driver is training."""


def _finite_or_none(value: float | int | None) -> float | int | None:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return None
    return value


def _optional_floats(values: Sequence[Any], count: int) -> list[float | None]:
    """``count`` optional columns from the given values: floats, None where absent, None or not finite."""
    padded = [*values, *[None] * count][:count]
    return [None if v is None else _finite_or_none(float(v)) for v in padded]


def database_folder(conn: sqlite3.Connection) -> Path | None:
    """The folder of the connection's database file (None for an in-memory database)."""
    for _, name, file in conn.execute("PRAGMA database_list"):
        if name == "main" and file:
            return Path(file).parent
    return None


class StoreWriter:
    """Applies records to one connection, committing each batch in one transaction.

    A ``finished`` record carries its policy's bytes; the writer puts them in ``results_dir``'s policies/ folder
    (default: the database's folder), on the driver's disk, wherever the run trained. Checkpoints live in
    ``storage``'s checkpoints/ folder (default: ``results_dir``). Files are deleted only when
    :func:`slackrl.files.artifacts.owned_by_run` says they are the run's own, in those folders; any other path a row
    names is left alone with a :class:`~slackrl.errors.SlackrlWarning`."""

    def __init__(self, conn: sqlite3.Connection, keep_checkpoints: bool = False, file_prefix: str = "",
                 results_dir: str | Path | None = None, storage: str | Path | None = None) -> None:
        self.conn = conn
        self.keep_checkpoints = keep_checkpoints
        self.file_prefix = file_prefix  # policy and checkpoint names start with it (GroupSpec.file_prefix)
        self.results_dir = Path(results_dir) if results_dir is not None else database_folder(conn)
        self.storage = Path(storage) if storage is not None else self.results_dir
        self._unlink_after_commit: list[tuple[int, str]] = []  # (run, path)
        self._resumed_from: dict[int, str | None] = {}  # run → the checkpoint its trainer started from

    # ------------------------------------------------------------ registration
    def register(self, experiment: Experiment, specs: Sequence[RunSpec],
                 task_facts: Mapping[str, TaskFacts] | None = None) -> list[RunRow]:
        """Insert the experiment and any of its runs not yet known; return every run's row (idempotent).

        The experiment's config joins its history (or, when known, becomes again the one most recently
        trained) and holds these runs. ``task_facts`` (|A|, simulator and action space per task) are stored with
        every run of that task that lacks them, so that readers (the report) need no environment."""
        config = json.dumps(experiment.resolved(), sort_keys=True)
        stamp = now()
        with atomic(self.conn):
            self.conn.execute(
                "INSERT INTO experiments (name, description, config, created_at, updated_at) VALUES (?, ?, ?, ?, ?)"
                " ON CONFLICT(name) DO UPDATE SET description = excluded.description, config = excluded.config,"
                " updated_at = excluded.updated_at",
                (experiment.name, experiment.description, config, stamp, stamp),
            )
            config_id = self._trained_config(experiment.name, experiment.config_hash, config, stamp)
            earlier = [self._finished_under_earlier_defaults(spec) for spec in specs]
            fresh = [spec for spec, old in zip(specs, earlier) if old is None]
            self.conn.executemany(  # in bulk: a sweep of thousands of runs registers in one statement
                "INSERT OR IGNORE INTO runs (experiment, task, method, seed, variant, config_hash, config,"
                " package_version, git_revision, status, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 'pending', ?)",
                [(spec.experiment, spec.task, spec.method, spec.seed, spec.variant, spec.config_hash,
                  json.dumps(spec.resolved(), sort_keys=True), __version__, git_revision(), stamp) for spec in fresh],
            )
            stored = {}
            for name in {spec.experiment for spec in fresh}:
                for run_id, *key, status, ckpt, ckpt_ep in self.conn.execute(
                        "SELECT run_id, task, method, seed, config_hash, status, checkpoint_path, checkpoint_episode"
                        " FROM runs WHERE experiment = ?", (name,)):
                    stored[(name, *key)] = RunRow(run_id, None, status, ckpt, ckpt_ep)  # type: ignore[arg-type]
            rows = []
            for spec, old in zip(specs, earlier):
                if old is not None:
                    rows.append(RunRow(old, spec, "finished", None, None))
                    continue
                row = stored[(spec.experiment, spec.task, spec.method, spec.seed, spec.config_hash)]
                rows.append(dataclasses.replace(row, spec=spec))
            self.conn.executemany("INSERT OR IGNORE INTO experiment_config_runs (config_id, run_id) VALUES (?, ?)",
                                  [(config_id, row.run_id) for row in rows])
            for task, facts in (task_facts or {}).items():
                self.conn.execute("UPDATE runs SET act_dim = ?, simulator = ? WHERE task = ? AND act_dim IS NULL",
                                  (facts.act_dim, facts.simulator, task))
                self.conn.execute("UPDATE runs SET action_space = ? WHERE task = ? AND action_space IS NULL",
                                  (facts.action_space, task))
        return rows

    def _trained_config(self, experiment: str, config_hash: str, config: str, stamp: str) -> int:
        """Record that this config of the experiment is being trained now; return its id."""
        (order,) = self.conn.execute("SELECT COALESCE(MAX(train_order), 0) + 1 FROM experiment_configs").fetchone()
        self.conn.execute(
            "INSERT INTO experiment_configs (experiment, config_hash, config, created_at, trained_at, train_order)"
            " VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT(experiment, config_hash) DO UPDATE SET"
            " trained_at = excluded.trained_at, train_order = excluded.train_order",
            (experiment, config_hash, config, stamp, stamp, order),
        )
        (config_id,) = self.conn.execute("SELECT config_id FROM experiment_configs WHERE experiment = ? AND"
                                         " config_hash = ?", (experiment, config_hash)).fetchone()
        return int(config_id)

    def register_imported(self, experiment: str, resolved: Mapping[str, Any], policy_path: str, facts: TaskFacts) -> int:
        """Store a model trained elsewhere (an SB3 baseline) as a finished run of ``experiment`` with origin
        'imported', belonging to no config; ``resolved`` holds task, method, seed and where it came from. Return
        its run id (the same one when the same model is imported again)."""
        digest = config_hash({k: v for k, v in resolved.items() if k != "test"})  # test settings: not its identity
        stamp = now()
        with atomic(self.conn):
            self.conn.execute(
                "INSERT OR IGNORE INTO experiments (name, description, config, created_at, updated_at) VALUES"
                " (?, '', ?, ?, ?)", (experiment, json.dumps({"name": experiment, "tasks": [resolved["task"]]}), stamp, stamp))
            return self._finished_run(experiment, resolved, digest, facts, policy_path, "imported")

    def register_baseline(self, experiment: str, resolved: Mapping[str, Any], facts: TaskFacts | None,
                          alongside: Iterable[int] = ()) -> int:
        """The finished run that holds a baseline condition's tests for one seed of a task (method 'fixed':
        nothing trains, no policy), ``resolved`` its config (:func:`slackrl.experiments.baseline_config`); found
        again when registered before. It joins every stored config that holds one of the runs ``alongside`` (the
        trained runs it is compared with), so that whatever shows them shows it too. Return its run id."""
        with atomic(self.conn):
            run_id = self._finished_run(experiment, resolved, config_hash(resolved), facts, None, "trained")
            self.conn.executemany(
                "INSERT OR IGNORE INTO experiment_config_runs (config_id, run_id) SELECT config_id, ? FROM"
                " experiment_config_runs WHERE run_id = ?", [(run_id, int(other)) for other in alongside])
        return run_id

    def _finished_run(self, experiment: str, resolved: Mapping[str, Any], digest: str, facts: TaskFacts | None,
                      policy: str | None, origin: str) -> int:
        """Insert a run that is finished when registered (unless it is known already); its id."""
        stamp = now()
        self.conn.execute(
            "INSERT OR IGNORE INTO runs (experiment, task, method, seed, config_hash, config, package_version,"
            " git_revision, status, created_at, started_at, finished_at, policy_path, act_dim, simulator,"
            " action_space, origin) VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'finished', ?, ?, ?, ?, ?, ?, ?, ?)",
            (experiment, resolved["task"], resolved["method"], resolved["seed"], digest,
             json.dumps(resolved, sort_keys=True), __version__, git_revision(), stamp, stamp, stamp, policy,
             *((facts.act_dim, facts.simulator, facts.action_space) if facts else (None, None, None)), origin))
        (run_id,) = self.conn.execute(
            "SELECT run_id FROM runs WHERE experiment = ? AND task = ? AND method = ? AND seed = ? AND config_hash = ?",
            (experiment, resolved["task"], resolved["method"], resolved["seed"], digest)).fetchone()
        return int(run_id)

    def _finished_under_earlier_defaults(self, spec: RunSpec) -> int | None:
        """The run id of a finished run that is ``spec`` under an earlier default (see RunSpec.earlier_config_hashes),
        when ``spec`` itself is not registered yet."""
        key = (spec.experiment, spec.task, spec.method, spec.seed)
        where = "experiment = ? AND task = ? AND method = ? AND seed = ? AND config_hash = ?"
        if not spec.earlier_config_hashes or self.conn.execute(f"SELECT 1 FROM runs WHERE {where}",
                                                               (*key, spec.config_hash)).fetchone():
            return None
        for old_hash in spec.earlier_config_hashes:
            row = self.conn.execute(f"SELECT run_id FROM runs WHERE {where} AND status = 'finished'",
                                    (*key, old_hash)).fetchone()
            if row:
                return int(row[0])
        return None

    def claim(self, rows: Sequence[RunRow], owner: str, retry_failed: bool = False) -> Claim:
        """Atomically take for ``owner`` every run of ``rows`` that needs training and nobody live is training: not
        finished, not failed (unless ``retry_failed``), not running under a live owner (:func:`owner_alive`)."""
        claimed, finished, failed, busy = [], 0, 0, 0
        with atomic(self.conn):
            for row in rows:
                status, run_owner, heartbeat, ckpt, ckpt_ep = self.conn.execute(
                    "SELECT status, owner, heartbeat_at, checkpoint_path, checkpoint_episode FROM runs WHERE run_id = ?",
                    (row.run_id,),
                ).fetchone()
                if status == "finished":
                    finished += 1
                    continue
                if status == "failed" and not retry_failed:
                    failed += 1
                    continue
                if status == "running" and owner_alive(run_owner, heartbeat):
                    busy += 1
                    continue
                if ckpt and not Path(ckpt).exists() and status == "failed":
                    ckpt = None  # --retry-failed of a run whose checkpoint is gone: train from scratch
                    self.conn.execute("UPDATE runs SET checkpoint_path = NULL, checkpoint_episode = NULL"
                                      " WHERE run_id = ?", (row.run_id,))
                self.conn.execute(
                    "UPDATE runs SET status = 'running', owner = ?, heartbeat_at = ?, error = NULL WHERE run_id = ?",
                    (owner, now(), row.run_id),
                )
                claimed.append(RunRow(row.run_id, row.spec, "running", ckpt, ckpt_ep))
        return Claim(claimed, finished, failed, busy)

    def shorter_twins(self, row: RunRow) -> list[tuple[int, int, str]]:
        """(episodes, run id, checkpoint) of each finished run that ``row`` would continue (the same run at fewer
        episodes, :func:`~slackrl.store.continuation.shorter_budget`, whose kept checkpoint is of its last episode),
        the longest first."""
        new = json.loads(json.dumps(row.spec.resolved(), sort_keys=True))
        twins = []
        for run_id, config, path, episode in self.conn.execute(
                "SELECT run_id, config, checkpoint_path, checkpoint_episode FROM runs WHERE experiment = ? AND"
                " task = ? AND method = ? AND seed = ? AND status = 'finished' AND checkpoint_path IS NOT NULL"
                " AND run_id != ?", (row.spec.experiment, row.spec.task, row.spec.method, row.spec.seed, row.run_id)):
            episodes = shorter_budget(new, json.loads(config))
            if episodes is not None and episode == episodes:
                twins.append((episodes, int(run_id), str(path)))
        return sorted(twins, reverse=True)

    def continue_from(self, row: RunRow, twin: int, checkpoint: str, episodes: int) -> RunRow:
        """Make claimed ``row`` start where finished run ``twin`` ended: its first ``episodes`` episodes are copied
        from the twin's, and it resumes from ``checkpoint`` (its own copy of the twin's final checkpoint)."""
        columns = ", ".join(EPISODE_COLUMNS)
        with atomic(self.conn):
            self.conn.execute("DELETE FROM episodes WHERE run_id = ?", (row.run_id,))
            self.conn.execute(f"INSERT INTO episodes (run_id, {columns}) SELECT ?, {columns} FROM episodes"
                              " WHERE run_id = ? AND episode < ?", (row.run_id, twin, episodes))
            self.conn.execute("UPDATE runs SET checkpoint_path = ?, checkpoint_episode = ? WHERE run_id = ?",
                              (checkpoint, episodes, row.run_id))
        return dataclasses.replace(row, checkpoint_path=checkpoint, checkpoint_episode=episodes)

    def release(self, run_ids: Iterable[int], status: str = "interrupted", error: str | None = None) -> None:
        """Return still-running runs to a resumable state (Ctrl-C, a dead worker)."""
        with atomic(self.conn):
            for run_id in run_ids:
                self.conn.execute(
                    "UPDATE runs SET status = ?, owner = NULL, error = COALESCE(?, error) WHERE run_id = ? AND"
                    " status = 'running'",
                    (status, error, run_id),
                )

    def outcome(self, run_id: int) -> tuple[str, str | None]:
        """(status, error) of a run as stored: what a summary of the sweep reports."""
        status, error = self.conn.execute("SELECT status, error FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        return str(status), (None if error is None else str(error))

    # ------------------------------------------------------------ tests
    def has_test_set(self, run_id: int, kind: str, p: float, amplitude: float, episodes: int,
                     perturb_squash: str = "") -> bool:
        """Whether this run already has a complete test set with these settings."""
        row = self.conn.execute(
            "SELECT 1 FROM test_sets WHERE run_id = ? AND kind = ? AND p = ? AND amplitude = ? AND episodes = ?"
            " AND perturb_squash = ?",
            (run_id, kind, p, amplitude, episodes, perturb_squash),
        ).fetchone()
        return row is not None

    def add_test_set(self, run_id: int, kind: str, p: float, amplitude: float, rows: Sequence[tuple[Any, ...]],
                     perturb_squash: str = "", metrics: Sequence[Mapping[str, float]] = (),
                     traces: Mapping[int, Mapping[str, Sequence[float]]] | None = None) -> int:
        """Store one complete test set: ``rows`` are (episode_return, length, action_norm[, log_pi[, entropy[,
        sampled_log_pi]]]) per episode — log_pi the mean ln π of the executed actions (None or NaN where the policy
        cannot score them), entropy the mean entropy of π(·|s) for discrete actions (None, or absent, for Box actions),
        sampled_log_pi the mean ln π of actions sampled from π(·|s) at the visited states; ``perturb_squash`` names the
        map of the perturbed tests' noise ('' for other tests and for discrete actions); ``metrics`` one {name: value}
        per episode (the task's episode metrics); ``traces`` {episode: {signal: values per step}} for the episodes that
        were traced."""
        with atomic(self.conn):
            cur = self.conn.execute(
                "INSERT INTO test_sets (run_id, kind, p, amplitude, episodes, created_at, perturb_squash)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (run_id, kind, p, amplitude, len(rows), now(), perturb_squash),
            )
            test_set_id = cur.lastrowid
            assert test_set_id is not None  # an INSERT always sets it
            self.conn.executemany(
                "INSERT INTO test_episodes (test_set_id, episode, episode_return, length, action_norm, log_pi, entropy,"
                " sampled_log_pi) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [(test_set_id, i, float(r), int(n), float(a), *_optional_floats(rest, 3))
                 for i, (r, n, a, *rest) in enumerate(rows)],
            )
            self.conn.executemany(
                "INSERT INTO test_metrics (test_set_id, episode, name, value) VALUES (?, ?, ?, ?)",
                [(test_set_id, i, str(name), _finite_or_none(float(value)))
                 for i, values in enumerate(metrics) for name, value in values.items()],
            )
            self.conn.executemany(
                "INSERT INTO test_traces (test_set_id, episode, name, step, value) VALUES (?, ?, ?, ?, ?)",
                [(test_set_id, int(episode), str(name), step, _finite_or_none(float(value)))
                 for episode, signals in (traces or {}).items() for name, values in signals.items()
                 for step, value in enumerate(values)],
            )
        return test_set_id

    # ------------------------------------------------------------ records
    def write(self, records: Sequence[RunRecord]) -> None:
        """Apply a batch of records in one transaction."""
        if not records:
            return
        self._unlink_after_commit = []
        with atomic(self.conn):
            for record in records:
                self._apply(record)
        # files go only once the database no longer names them (a crash before COMMIT keeps them)
        for run_id, path in dict.fromkeys(self._unlink_after_commit):
            self._remove_run_file(run_id, path)
        self._unlink_after_commit = []

    def _apply(self, record: RunRecord) -> None:
        """What one record does to the database."""
        match record:
            case RunStarted():
                self._on_started(record)
            case EpisodeEnded():
                self._on_episode(record)
            case CheckpointSaved():
                self._on_checkpoint(record)
            case RunFinished():
                self._on_finished(record)
            case RunFailed():
                self._on_failed(record)
            case RunInterrupted():
                self._on_interrupted(record)
            case TestSetDone():
                self._on_test_set(record)
            case TestFailed():
                pass  # reported to the user by the eval driver; nothing is stored
            case _:
                raise ValueError(f"not a record: {type(record).__name__} (expected one of"
                                 f" {', '.join(t.__name__ for t in RECORD_TYPES.values())})")

    def _remove_run_file(self, run_id: int, path: str) -> None:
        """Delete one of the run's own files; warn and keep anything else."""
        if self.results_dir is not None and owned_by_run(path, self.results_dir, self.file_prefix, run_id, self.storage):
            Path(path).unlink(missing_ok=True)
            return
        where = (f"{self.storage}'s checkpoints/ or {self.results_dir}'s policies/" if self.results_dir is not None
                 else "a results folder")
        warnings.warn(f"run {run_id}: left {path} in place: the database names it, but it is not one of this run's"
                      f" own files in {where}", SlackrlWarning, stacklevel=3)

    def _on_started(self, record: RunStarted) -> None:
        resumed = record.resumed_from_episode
        # rows after the checkpoint are replaced by the resumed run; a fresh start replaces them all
        self.conn.execute("DELETE FROM episodes WHERE run_id = ? AND episode >= ?", (record.run_id, resumed or 0))
        # the run's checkpoint is again the one it started from (a retried job may start from an older one
        # than the database last recorded: that one no longer matches the rows kept)
        start = record.checkpoint
        self._resumed_from[record.run_id] = start
        (old,) = self.conn.execute("SELECT checkpoint_path FROM runs WHERE run_id = ?", (record.run_id,)).fetchone()
        self.conn.execute("UPDATE runs SET checkpoint_path = ?, checkpoint_episode = ? WHERE run_id = ?",
                          (start, resumed if start else None, record.run_id))
        if old and old != start:
            self._unlink_after_commit.append((record.run_id, old))
        self.conn.execute(
            "UPDATE runs SET status = 'running', started_at = COALESCE(started_at, ?), heartbeat_at = ?,"
            " error = NULL, precision = COALESCE(?, precision), compile = COALESCE(?, compile), node = COALESCE(?, node)"
            " WHERE run_id = ?",
            (now(), now(), record.precision, record.compile, record.node, record.run_id),
        )

    def _on_episode(self, record: EpisodeEnded) -> None:
        values = [_finite_or_none(getattr(record, c)) for c in EPISODE_COLUMNS]
        values[EPISODE_COLUMNS.index("episode_return")] = record.episode_return
        self.conn.execute(
            f"INSERT OR REPLACE INTO episodes (run_id, {', '.join(EPISODE_COLUMNS)}) VALUES"
            f" ({', '.join('?' * (len(EPISODE_COLUMNS) + 1))})",
            (record.run_id, *values),
        )

    def _on_checkpoint(self, record: CheckpointSaved) -> None:
        row = self.conn.execute("SELECT checkpoint_path FROM runs WHERE run_id = ?", (record.run_id,)).fetchone()
        self.conn.execute(
            "UPDATE runs SET checkpoint_path = ?, checkpoint_episode = ? WHERE run_id = ?",
            (record.path, record.episode, record.run_id),
        )
        old = row[0] if row else None
        # superseded; the file the run started from stays until it finishes, for a retried job to start from
        if old and old != record.path and old != self._resumed_from.get(record.run_id):
            self._unlink_after_commit.append((record.run_id, old))

    def _write_policy(self, record: RunFinished) -> str | None:
        """Write the policy that travelled inside a finished record; its path, or None after marking the run failed
        (its checkpoints stay: ``--retry-failed`` resumes from the last one). A record without bytes names a file
        its trainer wrote itself."""
        data = record.policy
        if data is None:
            if record.policy_path is None:
                raise ValueError(f"finished record of run {record.run_id} carries neither a policy nor its path")
            return record.policy_path
        path = policy_path(self.results_dir if self.results_dir is not None else "results", self.file_prefix,
                           record.run_id).absolute()
        try:
            if not isinstance(data, bytes):
                raise TypeError(f"policy is a {type(data).__name__}, not bytes")
            write_atomic(path, data)
        except (OSError, TypeError, SlackrlError) as exc:  # SlackrlError: a policies/ folder planted as a link
            self._on_failed(RunFailed(record.run_id, error=f"trained, but its policy could not be written to {path}:"
                                                           f" {getattr(exc, 'strerror', None) or exc}"))
            return None
        return str(path)

    def _on_finished(self, record: RunFinished) -> None:
        policy = self._write_policy(record)
        if policy is None:
            return
        row = self.conn.execute("SELECT checkpoint_path FROM runs WHERE run_id = ?", (record.run_id,)).fetchone()
        self.conn.execute(
            "UPDATE runs SET status = 'finished', finished_at = ?, policy_path = ?, owner = NULL, error = NULL,"
            " checkpoint_path = CASE WHEN ? THEN checkpoint_path END,"
            " checkpoint_episode = CASE WHEN ? THEN checkpoint_episode END WHERE run_id = ?",
            (now(), policy, self.keep_checkpoints, self.keep_checkpoints, record.run_id),
        )
        recorded = row[0] if row else None
        known = [p for p in (recorded, self._resumed_from.pop(record.run_id, None)) if p]
        # this run's checkpoints: the recorded one, the one it started from, and any saved (or half-saved, as a
        # temporary file) by a process that died before their records reached the database
        if self.storage is not None:
            known += [str(p) for p in run_checkpoints(self.storage, self.file_prefix, record.run_id)]
        kept = _resolved(recorded) if self.keep_checkpoints and recorded else None
        self._unlink_after_commit.extend(
            (record.run_id, p) for p in dict.fromkeys(known) if kept is None or _resolved(p) != kept
        )

    def _on_failed(self, record: RunFailed) -> None:
        self.conn.execute(
            "UPDATE runs SET status = 'failed', error = ?, owner = NULL, finished_at = ? WHERE run_id = ?"
            " AND status != 'finished'",
            (record.error, now(), record.run_id),
        )
        if record.checkpoint_unreachable:  # nothing to resume from: --retry-failed starts over
            self.conn.execute("UPDATE runs SET checkpoint_path = NULL, checkpoint_episode = NULL WHERE run_id = ?"
                              " AND status = 'failed'", (record.run_id,))

    def _on_test_set(self, record: TestSetDone) -> None:
        r = record
        if not self.has_test_set(r.run_id, r.kind, r.p, r.amplitude, len(r.rows), r.perturb_squash):
            self.add_test_set(r.run_id, r.kind, r.p, r.amplitude, r.rows, r.perturb_squash, r.metrics, r.traces)

    def _on_interrupted(self, record: RunInterrupted) -> None:
        self.conn.execute(
            "UPDATE runs SET status = 'interrupted', owner = NULL, error = ? WHERE run_id = ? AND status = 'running'",
            (record.error, record.run_id),
        )


def _resolved(path: str) -> Path | None:
    """The absolute form of a stored path (None when it cannot be one), to compare two spellings of a file."""
    try:
        return Path(path).resolve()
    except (OSError, ValueError):
        return None
