"""``slackrl export``: one experiment's runs, episodes and tests as CSV or Parquet tables, or TensorBoard events.

The tables are ``slackrl.results.runs/episodes/tests`` of the runs the report shows (see
:mod:`slackrl.store.selection`), with each run's config as JSON text; Parquet needs pyarrow
(``pip install 'slackrl[parquet]'``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from slackrl.errors import ConfigError, SlackrlError
from slackrl.files.artifacts import experiment_folder
from slackrl.files.atomic import own_folder, write_atomic
from slackrl.store import results
from slackrl.store.selection import Selection, choose
from slackrl.store.source import Database

FORMATS = ("csv", "parquet", "tensorboard")
TABLES = ("runs", "episodes", "tests")


def default_export_dir(db: str | Path, experiment: str, fmt: str = "csv") -> Path:
    """``<db folder>/<db name>-<experiment>/export/<format>``, beside the report: one folder per format, so
    that TensorBoard's --logdir holds only event folders."""
    return experiment_folder(db, experiment) / "export" / fmt


def export_tables(db: Database, experiment: str,
                  selection: Selection | None = None) -> dict[str, pd.DataFrame]:
    """{'runs', 'episodes', 'tests'}: the read API's frames of the chosen runs (config as JSON text)."""
    all_runs = results.runs(db, experiment)
    stored = results.experiments(db).set_index("name")
    fallback = stored.at[experiment, "config"] if experiment in stored.index else {}
    ids = choose(db, experiment, all_runs, selection or Selection(), fallback).run_ids
    frames = {"runs": all_runs, "episodes": results.episodes(db, experiment), "tests": results.tests(db, experiment)}
    out = {name: f[f["run_id"].isin(ids)].reset_index(drop=True) for name, f in frames.items()}
    out["runs"]["config"] = out["runs"]["config"].map(lambda c: json.dumps(c, sort_keys=True))
    return out


def export(db: Database, experiment: str, fmt: str, out_dir: str | Path,
           selection: Selection | None = None) -> list[Path]:
    """Write the experiment's tables (or event folders) into ``out_dir``; return what was written."""
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    frames = export_tables(db, experiment, selection)
    if frames["runs"].empty:
        raise SlackrlError(f"experiment '{experiment}' has no runs to export")
    out = Path(out_dir)
    try:
        own_folder(out, named=True)
    except OSError as exc:
        raise SlackrlError(f"cannot create the export folder {out}: {exc.strerror}") from None
    if fmt == "tensorboard":
        from slackrl.export.tensorboard import write_runs

        runs = frames["runs"]
        return write_runs(out, runs, frames["episodes"], frames["tests"])
    paths = []
    for name in TABLES:
        path = out / f"{name}.{fmt}"
        if fmt == "csv":
            data = frames[name].to_csv(index=False).encode("utf-8")
        else:
            try:
                data = frames[name].to_parquet(index=False)
            except ImportError:
                raise SlackrlError("Parquet export needs pyarrow: pip install 'slackrl[parquet]'") from None
        write_atomic(path, data, folder_named=True)
        paths.append(path)
    return paths


def read_tables(folder: str | Path) -> dict[str, pd.DataFrame]:
    """The CSV tables an export wrote into ``folder``, as the read API returns them (each run's config a dict, ''
    for the empty texts); SlackrlError naming a missing or unreadable file."""
    frames = {}
    for name in TABLES:
        path = Path(folder) / f"{name}.csv"
        try:
            frames[name] = pd.read_csv(path, keep_default_na=True)
        except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise SlackrlError(f"cannot read the exported table {path}: {exc}") from None
    frames["runs"]["config"] = frames["runs"]["config"].map(json.loads)
    for frame in frames.values():
        for column in ("variant", "perturb_squash", "error"):
            if column in frame:
                frame[column] = frame[column].fillna("")
    return frames
