"""``slackrl report``: the paper's Figs. 1–6, extra α/Δ/aggregate panels, statistics (CSV, Markdown) and one
self-contained ``report.html`` for one experiment, from whatever the database holds so far.

>>> result = build_report("results/slackrl.db", "demo")   # doctest: +SKIP
>>> result.html, result.missing                          # doctest: +SKIP
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from html import escape
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from slackrl.errors import ConfigError, SlackrlError
from slackrl.files.artifacts import experiment_folder
from slackrl.files.atomic import own_folder, write_atomic
from slackrl.report import condition_table, figure_plan, figures, html, protocols, tables
from slackrl.report.data import ReportData, labels_of, load
from slackrl.report.stats import DEFAULT_REPS
from slackrl.report.style import method_label
from slackrl.store.selection import Definition, Selection
from slackrl.store.source import Database, is_connection

__all__ = ["FORMATS", "ReportResult", "build_report", "default_out_dir", "default_x", "parse_formats", "load",
           "ReportData", "Definition", "Selection"]

FORMATS = ("png", "pdf", "svg")
X_AXES = ("episodes", "steps")


@dataclass
class ReportResult:
    """What ``build_report`` wrote, and what it could not show."""

    experiment: str
    out_dir: Path
    html: Path
    paths: list[Path] = field(default_factory=list)
    """Every file written (figures in each format, statistics CSV/Markdown, report.html)."""
    missing: list[str] = field(default_factory=list)
    """Plain-language notes on absent runs, results and figures."""
    config_hash: str | None = None
    """The experiment config reported (None: all configs)."""
    superseded: str | None = None
    """One line on the runs of other configs left out, or None."""
    tests: str = ""
    """The test protocols shown (episodes, perturbation), one line."""
    left_out_tests: list[str] = field(default_factory=list)
    """Test sets of another protocol, left out."""


def parse_formats(text: str | Iterable[str]) -> tuple[str, ...]:
    """'png,pdf' (or an iterable) → ('png', 'pdf'); SlackrlError for an unknown format."""
    items = [t.strip().lower().lstrip(".") for t in (text.split(",") if isinstance(text, str) else text)]
    items = [t for t in items if t]
    if not items:
        raise ConfigError(f"--format: give at least one of {', '.join(FORMATS)}")
    for item in items:
        if item not in FORMATS:
            raise ConfigError(f"--format {item!r}: expected a comma-separated list of {', '.join(FORMATS)}")
    return tuple(dict.fromkeys(items))


def default_x(config: dict) -> str:
    """The curves' x axis by default: env steps for a steps budget, else episodes."""
    return "steps" if (config.get("budget") or {}).get("unit") == "steps" else "episodes"


def default_out_dir(db: Database, experiment: str) -> Path:
    """``<folder of the database>/<database name>-<experiment>/report`` (:func:`slackrl.files.artifacts.experiment_folder`)."""
    return experiment_folder(None if is_connection(db) else db, experiment) / "report"


def build_report(db: Database, experiment: str | None = None,
                 out_dir: str | Path | None = None, x: str | None = None, formats: Sequence[str] = ("png",),
                 smooth: int = 1, kind: str = "box", reps: int = DEFAULT_REPS, seed: int = 0,
                 selection: Selection | None = None,
                 delta_loss_curves: Mapping[str, object] | None = None,
                 test_episodes: int | None = None) -> ReportResult:
    """Write the report of ``experiment`` (the only one in ``db`` when None) into ``out_dir``.

    ``x``: 'episodes' or 'steps' on the curves' x axis (default: the experiment's budget unit); ``formats``: any
    of png, pdf, svg; ``smooth``: trailing moving-average window (episodes) of the curves; ``kind``: 'box' or
    'violin' for the test figures; ``reps``/``seed``: bootstrap replicates and its random seed; ``selection``:
    which runs (default: the config most recently trained); ``delta_loss_curves``: Fig. 1's data
    (``slackrl.algo.temperature.delta_loss_curves()``, computed by the caller: the report does not import the
    learner), Fig. 1 left out without them; ``test_episodes``: the test protocol's episode count (default: the
    experiment's, see :mod:`slackrl.report.protocols`).
    Raises SlackrlError with a one-line message for an unknown or empty experiment or a bad option.
    """
    if x is not None and x not in X_AXES:
        raise ConfigError(f"--x {x!r}: expected 'episodes' or 'steps'")
    formats = parse_formats(formats)
    if isinstance(smooth, bool) or not isinstance(smooth, int) or smooth < 1:
        raise ConfigError(f"--smooth {smooth!r}: expected a positive integer (1 = no smoothing)")
    if kind not in ("box", "violin"):
        raise ConfigError(f"--kind {kind!r}: expected 'box' or 'violin'")
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ConfigError(f"bootstrap reps {reps!r}: expected a positive integer")

    data = load(db, experiment, selection, test_episodes)
    x = x or default_x(data.config)
    out = Path(out_dir) if out_dir is not None else default_out_dir(db, data.experiment)
    try:
        own_folder(out, named=out_dir is not None)
    except OSError as exc:
        raise SlackrlError(f"cannot create the report folder {out}: {exc.strerror}") from None

    result = ReportResult(data.experiment, out, out / "report.html", missing=list(data.missing),
                          config_hash=data.config_hash, superseded=data.superseded,
                          tests=protocols.summary(data.protocols, labels_of(data)), left_out_tests=data.left_out_tests)
    statistics = tables.compute(data, np.random.default_rng(seed), reps=reps)
    result.missing.extend(statistics.notes)
    drawn = figure_plan.inputs(data, statistics, x, smooth, kind, delta_loss_curves)

    entries: list[html.FigureEntry] = []
    for key, draw in figure_plan.FIGURES.items():
        outcome = draw(drawn)
        if isinstance(outcome, str):
            result.missing.append(outcome)
        elif outcome is not None:
            written = figures.save(outcome.figure, out / key, formats)
            result.paths.extend(written)
            png = next((p.read_bytes() for p in written if p.suffix == ".png"), None) or figures.png_bytes(outcome.figure)
            title, caption = figure_plan.FIGURE_CAPTIONS[key]
            entries.append(html.FigureEntry(key, title, caption + outcome.caption_extra, png))

    table1 = drawn.table1
    if not table1.empty:
        result.paths.extend(condition_table.write(out, table1, data.experiment, condition_table.revision_note(data.runs)))
    result.paths.extend(write_statistics(out, statistics, data))
    if statistics.baseline is None:
        result.missing.append("only one method in this experiment: no method comparisons")

    sections = statistics_sections(statistics, data)
    if not table1.empty:
        sections.insert(0, ("Table I: test conditions", f"<p>{escape(condition_table.NOTE)}"
                                                        f" {escape(condition_table.revision_note(data.runs))}</p>"
                                                        + condition_table.html_table(table1)))
    page = html.render(data.experiment, data.description, entries, sections, tables.run_counts(data),
                       result.missing, data.config, run_configs(data), runs_note(data))
    write_atomic(result.html, page.encode("utf-8"), folder_named=True)
    result.paths.append(result.html)
    return result


def write_statistics(out: Path, statistics: tables.Statistics, data: ReportData) -> list[Path]:
    """stats_per_task.csv, stats_comparisons.csv, stats_aggregate.csv and statistics.md."""
    paths = []
    for name, frame in (("stats_per_task", statistics.per_task), ("stats_comparisons", statistics.comparisons),
                        ("stats_aggregate", statistics.aggregate_table())):
        path = out / f"{name}.csv"
        write_atomic(path, frame.to_csv(index=False).encode("utf-8"), folder_named=True)
        paths.append(path)
    lines = [f"# Statistics: {data.experiment}", "", tables.METHODS_NOTE, ""]
    for heading, frame in statistic_frames(statistics, data):
        lines += [f"## {heading}", "", tables.markdown(frame), ""]
    path = out / "statistics.md"
    write_atomic(path, "\n".join(lines).encode("utf-8"), folder_named=True)
    return paths + [path]


def statistic_frames(statistics: tables.Statistics, data: ReportData) -> list[tuple[str, object]]:
    """(heading, display table) for each metric's per-task and comparison tables, then the aggregates."""
    out = []
    for metric in tables.METRICS:
        per = statistics.per_task[statistics.per_task["metric"] == metric.key].drop(columns="metric")
        if per.empty:
            continue
        out.append((f"Per task: {metric.title}", tables.display(per, data.meta)))
        comp = statistics.comparisons[statistics.comparisons["metric"] == metric.key].drop(columns="metric")
        if not comp.empty:
            out.append((f"Method vs baseline: {metric.title}", tables.display(comp, data.meta)))
    if statistics.aggregate:
        out.append(("Aggregate over tasks (per pair of methods, on their shared tasks; 0 = untrained, 1 = best run)",
                    tables.display(statistics.aggregate_table(method_label), data.meta, label_methods=False)))
    return out


def statistics_sections(statistics: tables.Statistics, data: ReportData) -> list[tuple[str, str]]:
    """The statistics as HTML sections."""
    sections = [("How these are computed", f"<p>{escape(tables.METHODS_NOTE)}</p>")]
    sections += [(heading, html.table(frame)) for heading, frame in statistic_frames(statistics, data)]
    if len(sections) == 1:
        sections.append(("No statistics", "<p>No run has a test or a finished training curve yet.</p>"))
    return sections


def runs_note(data: ReportData) -> str:
    """The Runs section's first lines: which config is shown, what is left out, the tasks' names and the tests'
    protocol."""
    shown = f"Config {data.config_hash} ({data.config_label})" if data.config_hash else f"Runs of {data.config_label}"
    note = f"{shown}: {len(data.runs)} run{'s' if len(data.runs) != 1 else ''}."
    note += f" {data.superseded}." if data.superseded else ""
    aliases = [f"{m.label} = {t}" for t, m in data.meta.items() if m.label != t]
    note += f" Tasks: {', '.join(aliases)}." if aliases else ""
    if data.protocols:
        note += f" Tests shown: {protocols.summary(data.protocols, labels_of(data))}."
    return note + "".join(f" {line}." for line in data.left_out_tests)


def run_configs(data: ReportData) -> dict:
    """Per task: the resolved config of its newest run (minus identity fields), and how many configs differ."""
    out = {}
    for task in data.tasks:
        task_runs = data.runs[data.runs["task"] == task].sort_values("run_id")
        configs = [{k: v for k, v in c.items() if k not in ("seed", "method", "task")} for c in task_runs["config"]]
        distinct = {json.dumps(c, sort_keys=True) for c in configs}
        entry = dict(configs[-1]) if configs else {}
        entry["distinct_configs"] = len(distinct)
        entry["package_versions"] = sorted(set(task_runs["package_version"].dropna()))
        entry["git_revisions"] = sorted(set(task_runs["git_revision"].dropna()))
        out[data.meta[task].label] = entry
    return out
