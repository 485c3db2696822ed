"""Deleting what is no longer wanted: runs of superseded configs, failed runs, orphaned policy and checkpoint files.

``plan_prune`` and ``plan_delete`` only read; ``execute`` makes a plan and deletes exactly its rows in one
transaction, and its files after COMMIT (a crash in between leaves files no row names, which the next prune
lists as orphans).
Running runs are never touched, nor files of theirs; only files :func:`slackrl.files.artifacts.owned_by_run` says are a
run's own are deleted (an imported run's model file is the user's and stays).
"""

from __future__ import annotations

import os
import re
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping

from slackrl.errors import ConfigError
from slackrl.files.artifacts import CHECKPOINTS, POLICIES, owned_by_run
from slackrl.store import results
from slackrl.store.db import atomic
from slackrl.store.selection import IMPORTED, Definition, Selection, choose

FILE_FOLDERS = (POLICIES, CHECKPOINTS)


@dataclass(frozen=True)
class DoomedRun:
    """A run a plan deletes, with its episodes and tests."""

    run_id: int
    experiment: str
    task: str
    method: str
    seed: int
    status: str
    reason: str


@dataclass(frozen=True)
class DoomedConfig:
    """An entry of an experiment's config history a plan deletes."""

    experiment: str
    config_hash: str
    runs: int


@dataclass
class PrunePlan:
    """What would go (or went)."""

    runs: list[DoomedRun] = field(default_factory=list)
    configs: list[DoomedConfig] = field(default_factory=list)
    files: list[tuple[str, str]] = field(default_factory=list)
    """(path, why) of every file to delete."""
    notes: list[str] = field(default_factory=list)
    """What was left alone, and why."""

    @property
    def empty(self) -> bool:
        return not (self.runs or self.configs or self.files)

    def summary(self) -> str:
        """'3 runs, 1 config, 4 files'."""
        def count(n: int, word: str) -> str:
            return f"{n} {word}{'' if n == 1 else 's'}"
        return ", ".join([count(len(self.runs), "run"), count(len(self.configs), "config"), count(len(self.files), "file")])


def _entry(path: str | os.PathLike[str]) -> str:
    """One spelling of a directory entry: its folder resolved, its own name not (a link is the link, not its
    target, so deleting it removes only the entry)."""
    folder, name = os.path.split(os.path.abspath(path))
    return os.path.join(os.path.realpath(folder), name)


def _is_entry(path: str | os.PathLike[str]) -> bool:
    """A regular file or a link (whatever it points to: only the link would go), not a folder or a device."""
    return os.path.islink(path) or os.path.isfile(path)


def _file_pattern(prefix: str) -> re.Pattern[str]:
    """Names of this database's policy and checkpoint files (and their half-written temporaries): run id in group 1."""
    p = re.escape(prefix)
    return re.compile(rf"^(?:{p}run-(\d+)(?:-ep\d+)?\.pt|\.{p}run-(\d+)(?:-ep\d+)?\.pt\.\d+\.tmp)$")


def _files_of(run_ids: set[int], results_dir: Path | None, prefix: str) -> dict[int, list[str]]:
    """This database's files on disk under ``results_dir``, by the run id in their name."""
    out: dict[int, list[str]] = {}
    if results_dir is None:
        return out
    pattern = _file_pattern(prefix)
    for folder in FILE_FOLDERS:
        base = results_dir / folder
        if not base.is_dir():
            continue
        for path in sorted(base.iterdir()):
            match = pattern.match(path.name)
            if match and _is_entry(path):
                out.setdefault(int(match.group(1) or match.group(2)), []).append(str(path))
    return out


def plan_prune(db: str | Path | sqlite3.Connection, definitions: Mapping[str, Definition] | None = None,
               results_dir: str | Path | None = None, file_prefix: str = "", experiment: str | None = None,
               failed: bool = True, superseded: bool = True, orphans: bool = True) -> PrunePlan:
    """What a prune would delete: runs and configs other than each experiment's current config (the one in
    ``definitions``, which experiments.toml defines now, else the one most recently trained), failed runs, and
    files under ``results_dir``/policies and /checkpoints whose run is gone or that no run names any longer."""
    plan = PrunePlan()
    runs = results.runs(db, experiment)
    history = results.configs(db, experiment)
    links = results.config_runs(db, experiment)
    doomed: dict[int, str] = {}
    for name, group in runs.groupby("experiment", sort=True):
        definition = (definitions or {}).get(name)
        chosen = choose(db, name, group, Selection(definition=definition), {})
        trained = set(group.loc[group["origin"] != IMPORTED, "run_id"])
        if superseded:
            if definition is not None and not (chosen.run_ids & trained):
                plan.notes.append(f"experiment '{name}': no run of it as experiments.toml defines it now (config"
                                  f" {definition.config_hash}): none of its configs pruned (train it first)")
            else:
                for run_id in sorted(trained - chosen.run_ids):
                    doomed[run_id] = "superseded config"
                cfgs = history[history["experiment"] == name]
                survivors = set(group["run_id"]) - set(doomed)
                current_stored = chosen.config_hash in set(cfgs["config_hash"])
                for row in cfgs.itertuples():
                    held = set(links.loc[links["config_hash"] == row.config_hash, "run_id"])
                    if row.config_hash != chosen.config_hash and (current_stored or not held & survivors):
                        plan.configs.append(DoomedConfig(name, row.config_hash, len(held)))
        if failed:
            for run_id in group.loc[group["status"] == "failed", "run_id"]:
                doomed.setdefault(int(run_id), "failed")
    running = set(runs.loc[runs["status"] == "running", "run_id"])
    for run_id in sorted(running & set(doomed)):
        del doomed[run_id]
        plan.notes.append(f"run {run_id} is running: left alone")
    by_id = runs.set_index("run_id")
    plan.runs = [DoomedRun(int(i), by_id.at[i, "experiment"], by_id.at[i, "task"], by_id.at[i, "method"],
                           int(by_id.at[i, "seed"]), by_id.at[i, "status"], reason) for i, reason in sorted(doomed.items())]
    if orphans or plan.runs:
        plan.files = _doomed_files(db, set(doomed), results_dir, file_prefix, orphans)
    return plan


def plan_delete(db: str | Path | sqlite3.Connection, run_ids: Iterable[int], results_dir: str | Path | None = None,
                file_prefix: str = "") -> PrunePlan:
    """What deleting these runs would delete (ConfigError for an unknown or running run)."""
    runs = results.runs(db).set_index("run_id")
    plan = PrunePlan()
    for run_id in sorted(set(run_ids)):
        if run_id not in runs.index:
            raise ConfigError(f"unknown run {run_id} (see `slackrl runs`)")
        row = runs.loc[run_id]
        if row["status"] == "running":
            raise ConfigError(f"run {run_id} is running: stop its `slackrl train` first")
        plan.runs.append(DoomedRun(int(run_id), row["experiment"], row["task"], row["method"], int(row["seed"]),
                                   row["status"], "asked for"))
    plan.files = _doomed_files(db, {r.run_id for r in plan.runs}, results_dir, file_prefix, orphans=False)
    return plan


def _doomed_files(db: str | Path | sqlite3.Connection, doomed: set[int], results_dir: str | Path | None,
                  prefix: str, orphans: bool) -> list[tuple[str, str]]:
    runs = results.runs(db)
    named = {}  # entry → run id of every file a run names
    for row in runs.itertuples():
        for path in (row.policy_path, row.checkpoint_path):
            if isinstance(path, str) and path and row.origin != IMPORTED:
                named[_entry(path)] = int(row.run_id)
    files: dict[str, str] = {}
    folder = Path(results_dir) if results_dir is not None else None
    if folder is None:
        return []
    for entry, run_id in named.items():
        if run_id in doomed and _is_entry(entry) and owned_by_run(entry, folder, prefix, run_id):
            files[entry] = f"of deleted run {run_id}"
    running = set(runs.loc[runs["status"] == "running", "run_id"])
    known = set(runs["run_id"])
    for run_id, paths in _files_of(known | doomed, folder, prefix).items():
        for path in paths:
            entry = _entry(path)
            if entry in files or run_id in running or not owned_by_run(path, folder, prefix, run_id):
                continue
            if run_id in doomed:
                files[entry] = f"of deleted run {run_id}"
            elif orphans and run_id not in known:
                files[entry] = f"orphaned: run {run_id} is not in the database"
            elif orphans and entry not in named:
                files[entry] = f"orphaned: run {run_id} no longer names it"
    return sorted(files.items())


def execute(conn: sqlite3.Connection, make_plan: Callable[[sqlite3.Connection], PrunePlan]) -> PrunePlan:
    """Make the plan and delete its rows in one transaction (so it deletes exactly what it lists, whatever
    another process does meanwhile), then its files once COMMIT no longer lets a row name them."""
    with atomic(conn):
        plan = make_plan(conn)
        for config in plan.configs:
            conn.execute("DELETE FROM experiment_configs WHERE experiment = ? AND config_hash = ?",
                         (config.experiment, config.config_hash))
        for run in plan.runs:  # episodes, tests and config links go with their run (ON DELETE CASCADE)
            conn.execute("DELETE FROM runs WHERE run_id = ?", (run.run_id,))
    for path, _ in plan.files:
        Path(path).unlink(missing_ok=True)  # the entry: a link goes, what it points to stays
    return plan
