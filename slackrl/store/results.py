"""Public read API: the database as pandas DataFrames (long format, one row per run/episode/test episode).

``db`` is a path to the database or an open ``sqlite3.Connection``; ``experiment`` filters by name.
Each experiment keeps the history of its configs (``configs()``), each holding its runs. ``latest_only=True``
keeps the runs of each experiment's config most recently trained (and imported runs, which belong to no
config); ``config_hash=H`` those of one config (H or a unique prefix of it).
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pandas as pd

from slackrl.errors import ConfigError, did_you_mean
from slackrl.store.db import open_existing
from slackrl.store.heartbeat import owner_alive

LATEST_CONFIG = ("SELECT c.config_id FROM experiment_configs c WHERE c.experiment = {alias}.experiment"
                 " ORDER BY c.train_order DESC LIMIT 1")


def _query(db: str | Path | sqlite3.Connection, sql: str, params: tuple) -> pd.DataFrame:
    conn = open_existing(db)
    try:
        return pd.read_sql_query(sql, conn, params=params)
    finally:
        if conn is not db:
            conn.close()


def _where(db: str | Path | sqlite3.Connection, experiment: str | None, latest_only: bool,
           config_hash: str | None, alias: str = "r") -> tuple[str, tuple]:
    clauses, params = [], []
    if experiment is not None:
        clauses.append(f"{alias}.experiment = ?")
        params.append(experiment)
    if latest_only:
        clauses.append(
            f"({alias}.origin = 'imported' OR {alias}.run_id IN (SELECT cr.run_id FROM experiment_config_runs cr"
            f" WHERE cr.config_id = ({LATEST_CONFIG.format(alias=alias)})))"
        )
    if config_hash is not None:
        full = resolve_config_hash(db, experiment, config_hash)
        clauses.append(
            f"{alias}.run_id IN (SELECT cr.run_id FROM experiment_config_runs cr JOIN experiment_configs c ON"
            f" c.config_id = cr.config_id WHERE c.config_hash = ? AND c.experiment = {alias}.experiment)"
        )
        params.append(full)
    return (" WHERE " + " AND ".join(clauses)) if clauses else "", tuple(params)


def resolve_config_hash(db: str | Path | sqlite3.Connection, experiment: str | None, prefix: str) -> str:
    """The stored config hash that ``prefix`` starts (ConfigError when none or several do)."""
    known = configs(db, experiment)["config_hash"].drop_duplicates().tolist()
    matches = [h for h in known if h.startswith(prefix.lower())] if prefix else []
    where = f" of experiment '{experiment}'" if experiment else ""
    if len(matches) == 1:
        return matches[0]
    if len(matches) > 1:
        raise ConfigError(f"--config-hash {prefix}: matches {len(matches)} configs{where}; give more digits")
    listing = ", ".join(known) if known else "none"
    raise ConfigError(f"--config-hash {prefix}: no such config{where}{did_you_mean(prefix, known)}; known: {listing}")


def runs(db: str | Path | sqlite3.Connection, experiment: str | None = None, latest_only: bool = False,
         config_hash: str | None = None) -> pd.DataFrame:
    """run_id, experiment, task, method, seed, status, config (dict), started_at, finished_at, error, and
    variant ('' unless the experiment has variants), config_hash, checkpoint_path, policy_path, package_version, git_revision,
    act_dim and simulator (the task's |A| and 'MuJoCo' | 'PyBullet' | 'MinAtar' | 'Other'; missing for runs registered
    before slackrl recorded them), action_space ('box' | 'discrete'; missing for runs registered before slackrl knew
    discrete actions, all of them Box), precision ('fp32' | 'bf16': what the config's precision resolved to when it
    trained), origin ('trained', or 'imported' for a baseline tested with `slackrl eval --import-sb3`) and node (where
    the run trained last: a Ray node id, or a host name off Ray).

    A run stored as running whose driver is gone (its process on this host, or a stale heartbeat elsewhere) is
    'interrupted': the next `slackrl train` resumes it."""
    where, params = _where(db, experiment, latest_only, config_hash)
    frame = _query(
        db,
        f"SELECT r.run_id, r.experiment, r.task, r.method, r.seed, r.status, r.config, r.started_at, r.finished_at,"
        f" r.error, r.variant, r.config_hash, r.checkpoint_path, r.checkpoint_episode, r.policy_path, r.package_version,"
        f" r.git_revision, r.act_dim, r.simulator, r.action_space, r.precision, r.origin, r.node, r.owner,"
        f" r.heartbeat_at FROM runs r{where} ORDER BY r.run_id",
        params,
    )
    frame["config"] = frame["config"].map(json.loads)
    abandoned = [status == "running" and isinstance(owner, str) and not owner_alive(owner, beat)
                 for status, owner, beat in zip(frame["status"], frame["owner"], frame["heartbeat_at"])]
    frame.loc[abandoned, "status"] = "interrupted"
    return frame.drop(columns=["owner", "heartbeat_at"])


def episodes(db: str | Path | sqlite3.Connection, experiment: str | None = None, latest_only: bool = False,
             config_hash: str | None = None) -> pd.DataFrame:
    """run_id, experiment, task, method, seed, episode, env_step, episode_return, length, log_pi, action_norm,
    alpha, delta, wall_time (seconds since the run started), the mean losses of the episode, variant, and
    nu_optimizer / nu_target: the median degrees of freedom ν of AdaTerm over the member's tensors and of the
    AT-/CAT-soft target rule over its critics' tensors at the episode's end (NaN where the run uses neither, and
    for AdaTerm before its first step)."""
    where, params = _where(db, experiment, latest_only, config_hash)
    frame = _query(
        db,
        "SELECT e.run_id, r.experiment, r.task, r.method, r.seed, e.episode, e.env_step, e.episode_return, e.length,"
        " e.log_pi, e.action_norm, e.alpha, e.delta, e.wall_time, e.critic_loss, e.actor_loss, e.alpha_loss,"
        f" e.delta_loss, r.variant, e.nu_optimizer, e.nu_target FROM episodes e JOIN runs r ON r.run_id = e.run_id{where} ORDER BY e.run_id,"
        " e.episode",
        params,
    )
    return frame.astype({c: float for c in ("log_pi", "action_norm", "alpha", "delta", "critic_loss", "actor_loss",
                                             "alpha_loss", "delta_loss", "nu_optimizer", "nu_target")})


def tests(db: str | Path | sqlite3.Connection, experiment: str | None = None, latest_only: bool = False,
          config_hash: str | None = None) -> pd.DataFrame:
    """run_id, experiment, task, method, seed, kind ('deterministic' | 'perturbed' | a test condition of the task),
    p, amplitude, episode, episode_return, length, action_norm, log_pi (the episode's mean ln π of the executed
    actions under the learned policy; NaN for tests stored before slackrl recorded it, and where no policy acts, as
    in the 'fixed' baseline), entropy (discrete actions: the mean entropy of π(·|s) over the episode's states; NaN
    for Box actions), sampled_log_pi (the mean ln π of an action sampled from π(·|s) at each of the episode's states,
    not executed: comparable with training's episodic ln π; NaN for tests stored before slackrl recorded it and where
    no slackrl policy acts), perturb_squash (the map of the perturbation's noise, 'tanh' | 'squareplus'; '' for other
    tests and for discrete actions, whose perturbation is a uniformly random action), one column per episode metric
    the tasks report (e.g. tracking_error, exceedance, effort; NaN for tests without it), test_set_id and variant:
    one row per test episode."""
    where, params = _where(db, experiment, latest_only, config_hash)
    conn = open_existing(db)
    try:
        frame = pd.read_sql_query(
            "SELECT s.run_id, r.experiment, r.task, r.method, r.seed, s.kind, s.p, s.amplitude, t.episode,"
            " t.episode_return, t.length, t.action_norm, t.log_pi, t.entropy, t.sampled_log_pi, s.perturb_squash,"
            " s.test_set_id,"
            " r.variant FROM test_episodes t"
            " JOIN test_sets s ON s.test_set_id = t.test_set_id JOIN runs r ON r.run_id = s.run_id"
            f"{where} ORDER BY s.run_id, s.test_set_id, t.episode", conn, params=params)
        metrics = pd.read_sql_query(
            "SELECT m.test_set_id, m.episode, m.name, m.value FROM test_metrics m JOIN test_sets s ON"
            f" s.test_set_id = m.test_set_id JOIN runs r ON r.run_id = s.run_id{where}", conn, params=params)
    finally:
        if conn is not db:
            conn.close()
    frame = frame.astype({"log_pi": float, "entropy": float, "sampled_log_pi": float})
    if metrics.empty:
        return frame
    wide = metrics.astype({"value": float}).pivot(index=["test_set_id", "episode"], columns="name", values="value")
    wide.columns.name = None
    frame = frame.merge(wide.reset_index(), on=["test_set_id", "episode"], how="left")
    last = ["test_set_id", "variant"]
    return frame[[c for c in frame.columns if c not in last] + last]


def traces(db: str | Path | sqlite3.Connection, experiment: str | None = None, latest_only: bool = False,
           config_hash: str | None = None) -> pd.DataFrame:
    """The per-step signals of traced test episodes (a task's ``trace_signals``, e.g. its tracking error and
    impedance): run_id, experiment, task, method, seed, variant, kind, test_set_id, episode, name, step, value."""
    where, params = _where(db, experiment, latest_only, config_hash)
    return _query(
        db,
        "SELECT s.run_id, r.experiment, r.task, r.method, r.seed, r.variant, s.kind, x.test_set_id, x.episode,"
        " x.name, x.step, x.value FROM test_traces x JOIN test_sets s ON s.test_set_id = x.test_set_id"
        f" JOIN runs r ON r.run_id = s.run_id{where} ORDER BY x.test_set_id, x.episode, x.name, x.step",
        params,
    ).astype({"value": float})


def experiments(db: str | Path | sqlite3.Connection) -> pd.DataFrame:
    """name, description, config (dict), created_at, updated_at of every experiment."""
    frame = _query(db, "SELECT name, description, config, created_at, updated_at FROM experiments ORDER BY name", ())
    frame["config"] = frame["config"].map(json.loads)
    return frame


def configs(db: str | Path | sqlite3.Connection, experiment: str | None = None) -> pd.DataFrame:
    """Every experiment's config history: experiment, config_hash, config (dict), created_at, trained_at (when
    `slackrl train` last ran it), runs (how many it holds), latest (whether it is the one most recently trained),
    oldest first."""
    where, params = ("WHERE c.experiment = ?", (experiment,)) if experiment is not None else ("", ())
    frame = _query(
        db,
        "SELECT c.experiment, c.config_hash, c.config, c.created_at, c.trained_at,"
        " (SELECT COUNT(*) FROM experiment_config_runs cr WHERE cr.config_id = c.config_id) AS runs,"
        " c.train_order = (SELECT MAX(c2.train_order) FROM experiment_configs c2 WHERE c2.experiment = c.experiment)"
        f" AS latest FROM experiment_configs c {where} ORDER BY c.experiment, c.config_id",
        params,
    )
    frame["config"] = frame["config"].map(json.loads)
    frame["latest"] = frame["latest"].astype(bool)
    return frame


def config_runs(db: str | Path | sqlite3.Connection, experiment: str | None = None) -> pd.DataFrame:
    """Which runs each config holds: experiment, config_hash, run_id (a run shared by two configs appears twice)."""
    where, params = ("WHERE c.experiment = ?", (experiment,)) if experiment is not None else ("", ())
    return _query(
        db,
        "SELECT c.experiment, c.config_hash, cr.run_id FROM experiment_config_runs cr JOIN experiment_configs c"
        f" ON c.config_id = cr.config_id {where} ORDER BY c.experiment, c.config_id, cr.run_id",
        params,
    )


def test_set_span(db: str | Path | sqlite3.Connection, run_ids: list[int]) -> tuple[str | None, str | None]:
    """When the first and the last test set of ``run_ids`` were stored (ISO times; None, None without any)."""
    if not run_ids:
        return None, None
    marks = ", ".join("?" * len(run_ids))
    frame = _query(db, f"SELECT MIN(created_at) AS first, MAX(created_at) AS last FROM test_sets WHERE run_id IN ({marks})",
                   tuple(run_ids))
    first, last = (frame.iloc[0][c] for c in ("first", "last"))
    return (None if pd.isna(first) else str(first)), (None if pd.isna(last) else str(last))
