"""Statistics tables of the report (pandas DataFrames) and their CSV/Markdown forms."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal, Sequence

import numpy as np
import pandas as pd

from slackrl.report import data as rdata
from slackrl.report import scale, stats
from slackrl.report.style import method_label
from slackrl.store import selection


@dataclass(frozen=True)
class Metric:
    """A per-run score the statistics are computed on."""

    key: str
    name: str
    """Short name: 'test return'."""
    title: str
    scores: Callable[[rdata.ReportData], pd.DataFrame]
    aggregate: bool
    """Whether it enters the aggregate (normalised, over tasks) statistics."""


def _of_tasks(scores: pd.DataFrame, data: rdata.ReportData, discrete: bool) -> pd.DataFrame:
    """The scores of the tasks with discrete (or with Box) actions only."""
    return scores[scores["task"].isin(rdata.tasks_of_kind(data, discrete))]


METRICS: tuple[Metric, ...] = (  # key, short name, title, scores, aggregate
    Metric("test_return", "test return", "deterministic test return (median of a run's test episodes)",
           lambda d: rdata.run_test_scores(d.tests, "deterministic"), True),
    Metric("perturbed_return", "perturbed return", "perturbed test return (median of a run's test episodes)",
           lambda d: rdata.run_test_scores(d.tests, "perturbed"), True),
    Metric("perturbation_drop", "perturbation drop", "perturbed − deterministic test return (per run; below 0: the"
           " perturbation costs return)", lambda d: rdata.perturbation_drops(d.tests), True),
    Metric("action_norm", "action norm", "test action norm ‖a‖/√|A| (median of a run's deterministic test episodes)",
           lambda d: _of_tasks(rdata.run_test_scores(d.tests, "deterministic", "action_norm"), d, discrete=False),
           False),
    Metric("test_entropy", "test entropy", "discrete actions: entropy of π(·|s) in the deterministic tests (median of "
           "a run's episode means)",
           lambda d: _of_tasks(rdata.run_test_scores(d.tests, "deterministic", "entropy"), d, discrete=True), False),
    Metric("test_log_pi", "test ln π", "ln π of the executed actions in the deterministic tests (median of a run's"
           " episode means; Table I's log-likelihood)",
           lambda d: rdata.run_test_scores(d.tests, "deterministic", "log_pi").dropna(subset=["score"]), False),
    Metric("final_train_return", "final training return", "final training return (mean of the last 10% of a finished run's episodes)",
           rdata.final_train_returns, True),
)

PER_TASK_COLUMNS = ["metric", "task", "method", "n", "median", "mean", "sd", "iqm", "iqm_low", "iqm_high"]
COMPARISON_COLUMNS = ["metric", "task", "method", "baseline", "n_method", "n_baseline", "welch_t", "welch_p", "mwu_u",
                      "mwu_p", "prob_improvement", "cohens_d", "welch_p_holm", "mwu_p_holm"]
STAT_COLUMNS = COMPARISON_COLUMNS[6:12]
"""What ``stats.compare`` gives; the Holm columns adjust its p-values over each method's tasks × metrics."""
AGGREGATE_COLUMNS = ["metric", "statistic", "method", "pair", "point", "low", "high", "n_tasks", "n_runs", "tasks"]
RETURN_METRICS = ("test_return", "perturbed_return", "final_train_return")
"""The aggregate metrics that are returns (onto the scale); the perturbation drop is a difference of them."""


Statistic = Literal["iqm", "prob_improvement"]
"""What an aggregate estimate is: a method's interquartile mean, or the probability that it beats the baseline."""
STATISTIC_NAMES: dict[str, str] = {"iqm": "IQM (normalised)", "prob_improvement": "P(X > Y)"}
"""How the tables write each :data:`Statistic`."""


@dataclass(frozen=True)
class AggregateEstimate:
    """One aggregate statistic of one pair of methods on one metric, over the tasks both have scores for."""

    metric: str
    """A :class:`Metric` key."""
    statistic: Statistic
    pair: tuple[str, ...]
    """(method, baseline), or one method when there is nothing to compare."""
    method: str
    """Whose IQM it is; for P(X > Y), the method compared with the baseline (``pair[0]``)."""
    interval: stats.Interval
    n_tasks: int
    n_runs: int
    tasks: tuple[str, ...]
    """The labels of those tasks."""


@dataclass
class Statistics:
    """All statistics tables of one report."""

    per_task: pd.DataFrame
    comparisons: pd.DataFrame
    aggregate: list[AggregateEstimate]
    baseline: str | None
    notes: list[str]
    """What the aggregates leave out, and why."""

    def aggregate_table(self, label: Callable[[str], str] = str) -> pd.DataFrame:
        """The aggregate estimates as the rows of stats_aggregate.csv (:data:`AGGREGATE_COLUMNS`), each method
        written as ``label`` writes it."""
        return aggregate_table(self.aggregate, label)


def aggregate_table(estimates: Sequence[AggregateEstimate], label: Callable[[str], str] = str) -> pd.DataFrame:
    """One row per estimate: its statistic's name, the method ('slack > sac' for P(X > Y)), the pair ('slack vs
    sac'), the interval, the counts and the tasks (comma-separated); methods as ``label`` writes them."""
    rows = [{"metric": e.metric, "statistic": STATISTIC_NAMES[e.statistic],
             "method": " > ".join(map(label, e.pair)) if e.statistic == "prob_improvement" else label(e.method),
             "pair": " vs ".join(map(label, e.pair)), "point": e.interval.point, "low": e.interval.low, "high": e.interval.high,
             "n_tasks": e.n_tasks, "n_runs": e.n_runs, "tasks": ", ".join(e.tasks)} for e in estimates]
    return pd.DataFrame(rows, columns=AGGREGATE_COLUMNS)


def baseline_of(methods: list[str]) -> str | None:
    """The method the others are compared with: sac when present."""
    if len(methods) < 2:
        return None
    return "sac" if "sac" in methods else methods[0]


def compute(data: rdata.ReportData, rng: np.random.Generator, reps: int = stats.DEFAULT_REPS,
            level: float = stats.DEFAULT_LEVEL) -> Statistics:
    """Per-task summaries, per-task method comparisons and aggregate (normalised) statistics."""
    per_task: list[dict] = []
    comparisons: list[dict] = []
    aggregate: list[AggregateEstimate] = []
    notes: list[str] = []
    baseline = baseline_of(data.methods)
    scores_of = {m.key: rdata.by_task(m.scores(data), data.tasks, data.methods) for m in METRICS}
    for metric in METRICS:
        for task, per_method in scores_of[metric.key].items():
            for method, values in per_method.items():
                per_task.append({"metric": metric.key, "task": task, "method": method,
                                 **stats.summarize(values, rng, reps, level)})
            if baseline in per_method:
                for method in (m for m in per_method if m != baseline):
                    c = stats.compare(per_method[method], per_method[baseline])
                    comparisons.append({"metric": metric.key, "task": task, "method": method, "baseline": baseline,
                                        "n_method": c["n_x"], "n_baseline": c["n_y"],
                                        **{k: c[k] for k in STAT_COLUMNS}})
    ranges = scale.task_ranges(data.episodes, {k: scores_of[k] for k in RETURN_METRICS})
    for metric in METRICS:
        if metric.aggregate:
            rows, pair_notes = aggregate_rows(metric, scores_of[metric.key], ranges, data, baseline, rng, reps, level)
            aggregate += rows
            notes += pair_notes
    return Statistics(pd.DataFrame(per_task, columns=PER_TASK_COLUMNS), with_holm(comparisons), aggregate,
                      baseline, notes)


def pairs_of(methods: list[str], baseline: str | None) -> list[tuple[str, str | None]]:
    """(method, baseline) per method compared with the baseline; (method, None) when there is one method."""
    if baseline is None:
        return [(m, None) for m in methods[:1]]
    return [(m, baseline) for m in methods if m != baseline]


def aggregate_rows(metric: Metric, scores: dict[str, dict[str, np.ndarray]], ranges: dict[str, scale.TaskRange],
                   data: rdata.ReportData, baseline: str | None, rng: np.random.Generator, reps: int,
                   level: float) -> tuple[list[AggregateEstimate], list[str]]:
    """IQM of each method of a pair and P(method > baseline), on the tasks both have scores for (scaled by
    ``ranges``: see :mod:`slackrl.report.scale`); a note per pair that leaves tasks out."""
    difference = metric.key not in RETURN_METRICS
    scaled = {t: {m: ranges[t].scale(v, difference) for m, v in per.items()} for t, per in scores.items() if t in ranges}
    rows: list[AggregateEstimate] = []
    notes: list[str] = []
    for x, y in pairs_of(data.methods, baseline):
        pair = tuple(m for m in (x, y) if m is not None)
        if not any(np.isfinite(per.get(x, np.empty(0))).any() for per in scaled.values()):
            continue  # e.g. an imported baseline has no training return: nothing to say
        tasks = [t for t, per in scaled.items() if all(np.isfinite(per.get(m, np.empty(0))).any() for m in pair)]
        lacking = [data.meta[t].label for t in scaled if t not in tasks]
        if lacking:
            notes.append(f"aggregate {metric.name}, {' vs '.join(map(method_label, pair))}: over {len(tasks)} of"
                         f" {len(scaled)} tasks ({', '.join(lacking)}: not both tested)")
        if not tasks:
            continue
        matrices = {m: _matrix([scaled[t][m] for t in tasks]) for m in pair}
        compared = {(x, y): (x, y)} if y is not None else {}
        iqms, pois = stats.aggregate_intervals(matrices, compared, rng, reps, level)
        labels = tuple(data.meta[t].label for t in tasks)
        for method, iv in iqms.items():
            rows.append(AggregateEstimate(metric.key, "iqm", pair, method, iv, len(tasks),
                                          sum(c.size for c in stats.columns(matrices[method])), labels))
        for (a, b), iv in pois.items():
            n_runs = sum(u.size + v.size for u, v in zip(stats.columns(matrices[a]), stats.columns(matrices[b])))
            rows.append(AggregateEstimate(metric.key, "prob_improvement", pair, a, iv, len(tasks), n_runs, labels))
    return rows, notes


def _matrix(columns: list[np.ndarray]) -> np.ndarray:
    """Task columns of unequal length as one (runs, tasks) matrix, NaN-padded."""
    matrix = np.full((max(c.size for c in columns), len(columns)), np.nan)
    for j, c in enumerate(columns):
        matrix[: c.size, j] = c
    return matrix


def with_holm(comparisons: list[dict]) -> pd.DataFrame:
    """The comparison rows with Holm-adjusted Welch and Mann–Whitney p-values, one family per method (its
    comparisons with the baseline over every task and metric)."""
    frame = pd.DataFrame(comparisons, columns=COMPARISON_COLUMNS)
    for test in ("welch_p", "mwu_p") if len(frame) else ():
        frame[f"{test}_holm"] = frame.groupby("method")[test].transform(lambda p: stats.holm(p.to_numpy(dtype=float)))
    return frame


def run_counts(data: rdata.ReportData) -> pd.DataFrame:
    """Per config, task and method: runs by status, runs with curves, runs with each kind of test."""
    with_curves = set(data.episodes["run_id"])
    kinds = {k: set(data.tests.loc[data.tests["kind"] == k, "run_id"]) for k in rdata.TEST_KINDS}
    expected = len(data.config.get("seeds", []))
    labels = data.run_config if len(data.run_config) else pd.DataFrame({"run_id": data.runs["run_id"], "config": ""})
    planned = set(data.config.get("methods", [])) if not data.config.get("variants") else set()
    rows = []
    for label, group in labels.groupby("config", sort=False):
        in_config = data.runs[data.runs["run_id"].isin(set(group["run_id"]))]
        for task in data.tasks:
            for method in data.methods:
                r = in_config[(in_config["task"] == task) & (in_config["method"] == method)]
                if r.empty and (label in (selection.IMPORTED, selection.UNRECORDED) or method not in planned):
                    continue  # list only what such groups hold, and the methods the config plans
                ids = set(r["run_id"])
                status = r["status"].value_counts()
                rows.append({
                    "config": label, "task": data.meta[task].label, "method": method_label(method),
                    "expected": expected if label not in (selection.IMPORTED, selection.UNRECORDED) else len(r),
                    "registered": len(r), "finished": int(status.get("finished", 0)),
                    "running": int(status.get("running", 0)), "failed": int(status.get("failed", 0)),
                    "interrupted": int(status.get("interrupted", 0)), "pending": int(status.get("pending", 0)),
                    "with curves": len(ids & with_curves), "deterministic tests": len(ids & kinds["deterministic"]),
                    "perturbed tests": len(ids & kinds["perturbed"]),
                })
    return pd.DataFrame(rows)


# ------------------------------------------------------------------ formatting
def fmt(value: object, digits: int = 3) -> str:
    """Numbers to 3 significant digits, NaN as '—', p-values below 1e-4 in scientific notation."""
    if value is None:
        return "—"
    if isinstance(value, (bool, np.bool_)):
        return str(value)
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return "—"
        if value != 0 and abs(value) < 1e-4:
            return f"{value:.2e}"
        return f"{value:.{digits}g}" if abs(value) < 10 ** digits else f"{value:.0f}"
    return str(value)


DISPLAY_NAMES = {
    "n_method": "n", "n_baseline": "n (baseline)", "welch_t": "Welch t", "welch_p": "Welch p",
    "mwu_u": "Mann–Whitney U", "mwu_p": "Mann–Whitney p", "prob_improvement": "P(method > baseline)",
    "welch_p_holm": "Welch p (Holm)", "mwu_p_holm": "Mann–Whitney p (Holm)",
    "cohens_d": "Cohen's d", "n_tasks": "tasks", "n_runs": "runs",
}
TEXT_COLUMNS = ("config", "task", "method", "baseline", "metric", "statistic")


def display(frame: pd.DataFrame, meta: dict[str, rdata.TaskMeta] | None = None,
            label_methods: bool = True) -> pd.DataFrame:
    """A copy for people: task short names, method labels (unless the frame already has them), 'mean ± sd' and
    'IQM [95% CI]' columns, readable headers."""
    out = frame.copy()
    if "task" in out and meta:
        out["task"] = [meta[t].label if t in meta else t for t in out["task"]]
    if {"iqm", "iqm_low", "iqm_high"} <= set(out.columns):
        out["mean ± sd"] = [f"{fmt(m)} ± {fmt(s)}" if math.isfinite(s) else fmt(m) for m, s in zip(out["mean"], out["sd"])]
        out["IQM [95% CI]"] = [stats.Interval(p, lo, hi).format() for p, lo, hi in
                               zip(out["iqm"], out["iqm_low"], out["iqm_high"])]
        out = out.drop(columns=["iqm", "iqm_low", "iqm_high", "mean", "sd"])
    if {"point", "low", "high"} <= set(out.columns):
        out.insert(list(out.columns).index("point"), "estimate [95% CI]",
                   [stats.Interval(p, lo, hi).format() for p, lo, hi in zip(out["point"], out["low"], out["high"])])
        out = out.drop(columns=["point", "low", "high"])
    for col in ("method", "baseline") if label_methods else ():
        if col in out:
            out[col] = [method_label(str(m)) for m in out[col]]
    return out.rename(columns=DISPLAY_NAMES)


def markdown(frame: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table (no extra dependency)."""
    if frame.empty:
        return "_(no rows)_\n"
    header = [str(c) for c in frame.columns]
    body = [[fmt(v).replace("|", "\\|") for v in row] for row in frame.itertuples(index=False)]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines) + "\n"


METHODS_NOTE = (
    "IQM: interquartile mean, scipy.stats.trim_mean(x, 0.25) (rliable's convention). 95% CIs: percentile "
    "stratified bootstrap (runs resampled within each task). Per task: Welch's t-test (unequal variances), "
    "two-sided Mann–Whitney U test, probability of improvement P(X > Y) = P(x > y) + ½P(x = y) over all pairs of "
    "runs, effect size Cohen's d = (mean X − mean Y) / pooled sd; Holm-adjusted p-values over each method's "
    "comparisons with the baseline across all tasks and metrics. " + scale.NOTE + " Each method is compared with "
    "the baseline on the tasks both have scores for: per pair, the IQM of each (pooling the pair's tasks' runs) and "
    "P(X > Y), the mean over those tasks."
)


def metric(key: str) -> Metric:
    """The metric with this key."""
    return next(m for m in METRICS if m.key == key)
