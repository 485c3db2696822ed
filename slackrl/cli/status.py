"""Tables for `slackrl runs`, `slackrl status` and `slackrl experiments`, computed from the read API."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import pandas as pd
from rich.table import Table

from slackrl.errors import SlackrlError
from slackrl.store import results
from slackrl.store.selection import IMPORTED, Definition, Selection, choose

STATUSES = ("pending", "queued", "running", "interrupted", "finished", "failed")


def run_progress(db: str, experiment: str | None) -> pd.DataFrame:
    """One row per run: status, episodes and env steps done, latest return, budget and ETA (seconds).

    A run a driver has claimed but not started yet (it waits for a free worker) shows as 'queued'; the
    database keeps it as 'running' (owned). Rates are measured after learning_starts; a run with no such
    rate yet takes the median of its task's runs that have one, else its rate so far.
    """
    runs = results.runs(db, experiment)
    if runs.empty:
        raise SlackrlError(f"no runs{' for experiment ' + repr(experiment) if experiment else ''} in {db}")
    eps = results.episodes(db, experiment).sort_values(["run_id", "episode"])
    last = eps.groupby("run_id").tail(1).set_index("run_id")
    by_run = dict(tuple(eps.groupby("run_id")))
    rows = []
    for run in runs.itertuples():
        budget = run.config.get("budget") or {"unit": "steps", "amount": 0}
        train = run.config.get("train") or {}  # an imported run has no training settings
        done_eps = int(last.loc[run.run_id, "episode"]) + 1 if run.run_id in last.index else 0
        steps = int(last.loc[run.run_id, "env_step"]) if run.run_id in last.index else 0
        wall = float(last.loc[run.run_id, "wall_time"]) if run.run_id in last.index else 0.0
        done = steps if budget["unit"] == "steps" else done_eps
        raw_rate = done / wall if wall > 0 else math.nan
        rate = _learning_rate(by_run.get(run.run_id), budget["unit"], train.get("learning_starts", 0))
        queued = run.status == "running" and pd.isna(run.started_at) and done == 0
        rows.append(dict(
            run_id=run.run_id, experiment=run.experiment, task=run.task,
            method=f"{run.method}:{run.variant}" if run.variant else run.method, seed=run.seed,
            status="queued" if queued else run.status, episodes=done_eps, env_steps=steps,
            latest_return=float(last.loc[run.run_id, "episode_return"]) if run.run_id in last.index else math.nan,
            budget=f"{budget['amount']} {budget['unit']}" if budget["amount"] else "—",
            # finished: 100 % (a steps budget ends mid-episode; a baseline or imported run trains nothing here)
            progress=1.0 if run.status == "finished" or not budget["amount"] else done / budget["amount"],
            remaining=max(budget["amount"] - done, 0), unit=budget["unit"], rate=rate, raw_rate=raw_rate,
            error=run.error if isinstance(run.error, str) else "",
            precision=_precision_cell(train.get("precision"), run.precision),
        ))
    frame = pd.DataFrame(rows)
    measured = frame[frame["rate"] > 0].groupby(["task", "unit"])["rate"].median()
    fallback = pd.Series([measured.get((t, u), math.nan) for t, u in zip(frame["task"], frame["unit"])], frame.index)
    rate = frame["rate"].where(frame["rate"] > 0, fallback.where(fallback > 0, frame["raw_rate"]))
    frame["eta_s"] = (frame["remaining"] / rate).where(frame["status"] != "finished", 0.0)
    return frame


def _learning_rate(episodes: pd.DataFrame | None, unit: str, learning_starts: int) -> float:
    """Budget units per second once updates run (the random-action warm-up is much faster); NaN until two
    episodes past ``learning_starts`` exist."""
    if episodes is None:
        return math.nan
    learned = episodes[episodes["env_step"] > learning_starts]
    if len(learned) < 2:
        return math.nan
    first, final = learned.iloc[0], learned.iloc[-1]
    seconds = float(final["wall_time"] - first["wall_time"])
    done = float(final["env_step"] - first["env_step"]) if unit == "steps" else float(final["episode"] - first["episode"])
    return done / seconds if seconds > 0 else math.nan


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    if seconds < 60:
        return f"{seconds:.0f}s"
    if seconds < 3600:
        return f"{seconds / 60:.0f}m"
    return f"{seconds / 3600:.1f}h"


def _eta_cell(status: str, seconds: float) -> str:
    """Blank once finished; in parentheses while queued (training time once it starts)."""
    if status == "finished":
        return ""
    return f"({_fmt_eta(seconds)})" if status == "queued" else _fmt_eta(seconds)


def _precision_cell(asked: str | None, resolved: str | None) -> str:
    """'bf16', or 'auto → fp32' when the config left it to the machine; '' before the run started."""
    if not isinstance(resolved, str):
        return f"{asked} (not started)" if asked == "auto" else (asked or "")
    return f"auto → {resolved}" if asked == "auto" else resolved


def _fmt_return(value: float) -> str:
    return "" if not math.isfinite(value) else f"{value:.1f}"


def runs_table(db: str, experiment: str | None = None) -> Table:
    """Every run, one line each."""
    frame = run_progress(db, experiment)
    table = Table(title=f"runs in {db}")
    for col in ("run", "experiment", "task", "method", "seed", "status", "episodes", "latest return", "budget",
                "precision", "error"):
        table.add_column(col, overflow="fold")
    for r in frame.itertuples():
        table.add_row(str(r.run_id), r.experiment, r.task, r.method, str(r.seed), r.status, str(r.episodes),
                      _fmt_return(r.latest_return), r.budget, r.precision, r.error[:80])
    return table


def status_tables(db: str, experiment: str | None = None) -> list[Table]:
    """Per experiment: counts by status, then the unfinished runs with progress and ETA."""
    frame = run_progress(db, experiment)
    tables = []
    for name, group in frame.groupby("experiment", sort=True):
        counts = group["status"].value_counts()
        running = max(int(counts.get("running", 0)), 1)
        unfinished = group[group.status.isin(("pending", "queued", "running", "interrupted"))]
        # run-seconds left, shared by the runs training at once; unknown while any run has no estimate
        eta = unfinished["eta_s"].sum(min_count=len(unfinished)) / running if not unfinished.empty else 0.0
        summary = " · ".join(f"{s} {int(counts.get(s, 0))}" for s in STATUSES)
        table = Table(title=f"{name}: {summary} · ETA {_fmt_eta(eta)}",
                      caption="queued: claimed, waiting for a worker; (ETA) = its training time once started")
        for col in ("run", "task", "method", "seed", "status", "episodes", "progress", "latest return", "ETA"):
            table.add_column(col)
        for r in group.itertuples():
            table.add_row(str(r.run_id), r.task, r.method, str(r.seed), r.status, str(r.episodes),
                          f"{100 * r.progress:.0f}%", _fmt_return(r.latest_return),
                          _eta_cell(r.status, r.eta_s))
        tables.append(table)
    return tables


def experiments_table(db: str, definitions: Mapping[str, Definition], descriptions: Mapping[str, str],
                      source: str) -> Table:
    """One line per experiment of the file (``definitions``) or of the database: its configs, the one current
    (as the file defines it now, else the one most recently trained), and its runs shown and superseded."""
    runs = results.runs(db) if Path(db).is_file() or db == ":memory:" else pd.DataFrame(columns=["experiment"])
    history = results.configs(db) if len(runs.columns) > 1 else pd.DataFrame(columns=["experiment", "config_hash"])
    stored = results.experiments(db).set_index("name")["description"] if len(runs.columns) > 1 else pd.Series(dtype=str)
    table = Table(title=f"experiments in {source} and {db}")
    for col in ("experiment", "in file", "configs", "current config", "runs", "finished", "failed", "imported",
                "superseded runs", "description"):
        table.add_column(col, overflow="fold")
    for name in sorted(set(definitions) | set(runs["experiment"]) | set(stored.index)):
        group = runs[runs["experiment"] == name]
        stored_hashes = set(history.loc[history["experiment"] == name, "config_hash"])
        definition = definitions.get(name)
        if group.empty:
            shown, current = group, definition.config_hash if definition else ""
            hidden = 0
        else:
            chosen = choose(db, name, group, Selection(definition=definition), {})
            shown = group[group["run_id"].isin(chosen.run_ids)]
            current = chosen.config_hash or ""
            hidden = len(group) - len(shown)
        if current and current not in stored_hashes:
            current += " (not trained)"
        status = shown["status"].value_counts() if len(shown) else pd.Series(dtype=int)
        imported = int((shown["origin"] == IMPORTED).sum()) if len(shown) else 0
        table.add_row(name, "yes" if definition else "no", str(len(stored_hashes)), current, str(len(shown)),
                      str(int(status.get("finished", 0))), str(int(status.get("failed", 0))), str(imported),
                      str(hidden), descriptions.get(name) or str(stored.get(name, "") or ""))
    return table
