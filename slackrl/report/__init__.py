"""``slackrl report``: the paper's Figs. 1–6, extra α/Δ/aggregate panels, statistics (CSV, Markdown) and one
self-contained ``report.html`` for one experiment, from whatever the database holds so far.

>>> result = build_report("results/slackrl.db", "demo")   # doctest: +SKIP
>>> result.html, result.missing                          # doctest: +SKIP
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from html import escape
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from slackrl.atomicfile import own_folder, write_atomic
from slackrl.errors import ConfigError, SlackrlError
from slackrl.report import conditions, figures, html, protocols, stats, tables
from slackrl.report import data as rdata
from slackrl.report.data import ReportData, load
from slackrl.report.stats import DEFAULT_REPS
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
    """``<folder of the database>/<database name>-<experiment>/report`` (results/slackrl-demo/report for the
    default database): results/a.db and results/b.db never write into one folder, as with policy files."""
    safe = re.sub(r"[^\w.+-]", "_", experiment) or "experiment"
    if is_connection(db) or str(db) == ":memory:":
        return Path("results") / safe / "report"
    return Path(db).parent / f"{Path(db).stem}-{safe}" / "report"


SHARED_SCALE = "(R − min)/(max − min) per task, one scale for Figs. 4 and 6"
"""How Figs. 4 and 6 normalise returns, written on their axes."""

FIGURE_CAPTIONS = {
    "fig2_returns": ("Fig. 2: learning curves of the return",
                     "Training return of the sampled actions per episode: median over seeds (line) and interquartile "
                     "range (band); simulators as rows."),
    "fig3_log_pi": ("Fig. 3: learning curves of ln π",
                    "Episodic mean ln π of the sampled actions (the negative policy entropy; for discrete actions the "
                    "exact Σ_a π ln π of each state). Dashed: ln π = −H*, where SAC's temperature tuning pins it (= |A| "
                    "for the default H* = −|A|); lower ln π is higher entropy."),
    "fig1_delta_loss": ("Fig. 1: loss function for the slack variable Δ",
                        "The learner's own Δ loss (eq. 12) against the constraint error e = ln π + H* + Δ at a fixed "
                        "ln π and α, for Δ ∈ [0, Δ̄]; dashed: e = ±ε. With the error switch (the text's reading) the "
                        "loss falls toward e = −ε from both sides, the equilibrium the paper describes; the literal "
                        "switch on Δ > ε has its minima at Δ = 0 and at e = 0 instead."),
    "fig4_test_returns": ("Fig. 4: test returns with deterministic actions",
                          "Each point is one seed's median return over its deterministic test episodes, normalised per "
                          "task by that task's min and max over all methods, seeds and both kinds of test "
                          "(deterministic and perturbed): the scale of Fig. 6."),
    "fig5_action_norm": ("Fig. 5: norm of the actions in the deterministic tests",
                         "Each point is one seed's median over its test episodes of the mean normalised action norm "
                         "‖a‖₂/√|A| (actions in (−1, 1)^|A|)."),
    "fig5_entropy": ("Fig. 5 for discrete actions: entropy of the policy in the deterministic tests",
                     "In place of the action norm (a one-hot action's norm is always 1/√|A|): each point is one seed's "
                     "median over its test episodes of the mean entropy H(π(·|s)) of the action distribution at the "
                     "visited states (between 0, deterministic, and ln |A|, uniform)."),
    "fig6_perturbed_returns": ("Fig. 6: test returns on the perturbed tasks",
                               "As Fig. 4 for tests in which, at each step with probability p, the action is replaced "
                               "by squashed Gaussian noise (a uniformly random action, for discrete actions), on Fig. 4's "
                               "per-task scale: a method that falls from its Fig. 4 level loses return to the "
                               "perturbation (the drop table has the numbers)."),
    "extra_alpha": ("Extra: temperature α over training", "Median and interquartile range over seeds, log scale."),
    "extra_delta": ("Extra: mean slack Δ over training",
                    "Episodic mean of Δ(s) for slack runs (SAC has none). Dashed: the upper bound Δ̄ = |A| ln 2 − H* "
                    "(ln |A| − H* for discrete actions)."),
    "extra_nu_optimizer": ("Extra: AdaTerm's degrees of freedom ν over training",
                           "The median over a run's parameter tensors (actor, critics, temperature) of AdaTerm's ν at "
                           "each episode's end: median and interquartile range over seeds. ν starts at k + ε ≈ 1; it "
                           "grows while gradients look like the past ones and falls at outliers (more robust)."),
    "extra_nu_target": ("Extra: the target rule's degrees of freedom ν over training",
                        "The median over a run's critic tensors of AT-/CAT-soft's ν at each episode's end: median and "
                        "interquartile range over seeds. Large ν: the target update approaches Polyak averaging."),
    "fig_test_episode": ("Table I's test conditions: one test episode per method",
                         "Tracking error (dashed: the 0.05 m threshold of eq. 14) and impedance (k_p, k_d per axis: solid "
                         "x, dashed y, dotted z) over one test episode of each method, the same trajectory for each "
                         "(episode 0 of the lowest seed)."),
    "extra_aggregate": ("Extra: aggregate performance over tasks",
                        "One row per method compared with the baseline, over the tasks both have scores for: the IQM "
                        "of each on every metric with 95% stratified-bootstrap CIs, and the probability of "
                        "improvement over the baseline (dashed: 0.5, no difference). Scale, per task: 0 = untrained "
                        "(median return of the runs' first training episode), 1 = best run (highest test score or "
                        "final training return); the perturbation drop in units of that range. Not the scale of "
                        "Figs. 4 and 6."),
}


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
    rng = np.random.default_rng(seed)
    statistics = tables.compute(data, rng, reps=reps)
    result.missing.extend(statistics.notes)

    entries: list[html.FigureEntry] = []

    def emit(key: str, fig, caption_extra: str = "") -> None:
        written = figures.save(fig, out / key, formats)
        result.paths.extend(written)
        png = next((p.read_bytes() for p in written if p.suffix == ".png"), None) or figures.png_bytes(fig)
        title, caption = FIGURE_CAPTIONS[key]
        entries.append(html.FigureEntry(key, title, caption + caption_extra, png))

    if delta_loss_curves:  # the figures in the paper's order: 1, 2, 3, 4, 5, 6, then the extras
        emit("fig1_delta_loss", figures.delta_loss_figure(delta_loss_curves))
    smooth_note = f" Curves smoothed by a trailing mean over {smooth} episodes." if smooth > 1 else ""
    have_curves = not data.episodes.empty
    if have_curves:
        emit("fig2_returns", figures.returns_figure(data, x, smooth), smooth_note)
        emit("fig3_log_pi", figures.log_pi_figure(data, x, smooth), smooth_note)
    else:
        result.missing.append("Figs. 2 and 3 not drawn: no training episodes recorded yet")

    det = rdata.by_task(rdata.run_test_scores(data.tests, "deterministic"), data.tasks, data.methods)
    perturbed_frame = rdata.run_test_scores(data.tests, "perturbed")
    pert = rdata.by_task(perturbed_frame, data.tasks, data.methods)
    bounds = {t: b for t in data.tasks if (b := stats.min_max_bounds(det.get(t, {}), pert.get(t, {}))) is not None}
    if det:
        emit("fig4_test_returns", figures.score_figure(data, det, f"Deterministic test return, {SHARED_SCALE}", normalise=True, kind=kind,
                                                       bounds=bounds), protocol_note(data, "deterministic"))
        box_tasks, discrete_tasks = rdata.tasks_of_kind(data, False), rdata.tasks_of_kind(data, True)
        if box_tasks:
            norms = rdata.by_task(rdata.run_test_scores(data.tests, "deterministic", "action_norm"), box_tasks,
                                  data.methods)
            emit("fig5_action_norm",
                 figures.score_figure(data, norms, "Action norm ‖a‖₂/√|A|", kind=kind, tasks=box_tasks))
        if discrete_tasks:
            entropies = rdata.by_task(rdata.run_test_scores(data.tests, "deterministic", "entropy"), discrete_tasks,
                                      data.methods)
            emit("fig5_entropy", figures.score_figure(data, entropies, "Entropy of π(·|s)", kind=kind,
                                                      tasks=discrete_tasks))
    else:
        result.missing.append("Figs. 4 and 5 not drawn: no deterministic tests yet (run `slackrl eval`)")

    if pert:
        ps = {t: sorted(set(perturbed_frame.loc[perturbed_frame["task"] == t, "p"])) for t in pert}

        def p_title(meta: rdata.TaskMeta) -> str:
            values = ps.get(meta.task)
            return (f"{meta.label}: perturbation probability {', '.join(f'{v:g}' for v in values)}" if values
                    else meta.label)

        emit("fig6_perturbed_returns",
             figures.score_figure(data, pert, f"Perturbed test return, {SHARED_SCALE}", normalise=True, kind=kind, title=p_title,
                                  bounds=bounds), protocol_note(data, "perturbed"))
    else:
        result.missing.append("Fig. 6 not drawn: no perturbed tests yet (run `slackrl eval --perturb`)")

    if have_curves:
        if data.episodes["alpha"].notna().any():
            emit("extra_alpha", figures.alpha_figure(data, x, smooth), smooth_note)
        if data.episodes["delta"].notna().any():
            emit("extra_delta", figures.delta_figure(data, x, smooth), smooth_note)
        else:
            result.missing.append("Δ figure not drawn: no slack run recorded Δ")
        for column in ("nu_optimizer", "nu_target"):
            if column in data.episodes and data.episodes[column].notna().any():
                emit(f"extra_{column}", figures.dof_figure(data, column, x, smooth), smooth_note)

    pairs = aggregate_pairs(statistics.aggregate)
    if pairs:
        emit("extra_aggregate", figures.aggregate_figure(pairs, [tables.metric(k).name for k in ("perturbation_drop",)]))

    table1 = conditions.table(data.tests, conditions.listed_conditions(data.runs))
    if not table1.empty:
        shown = conditions.traced_episodes(data.traces, table1)
        if shown:
            emit("fig_test_episode", figures.trace_figure(shown, str(table1["test"].iloc[0])))
        result.paths.extend(conditions.write(out, table1, data.experiment, conditions.revision_note(data.runs)))

    result.paths.extend(write_statistics(out, statistics, data))
    if statistics.baseline is None:
        result.missing.append("only one method in this experiment: no method comparisons")

    sections = statistics_sections(statistics, data)
    if not table1.empty:
        sections.insert(0, ("Table I: test conditions", f"<p>{escape(conditions.NOTE)}"
                                                        f" {escape(conditions.revision_note(data.runs))}</p>"
                                                        + conditions.html_table(table1)))
    page = html.render(data.experiment, data.description, entries, sections, tables.run_counts(data),
                       result.missing, data.config, run_configs(data), runs_note(data))
    write_atomic(result.html, page.encode("utf-8"), folder_named=True)
    result.paths.append(result.html)
    return result


def aggregate_pairs(agg) -> list[figures.PairAggregate]:
    """The aggregate table as one ``PairAggregate`` per pair of methods, in the table's order."""
    out = []
    for pair, rows in agg.groupby("pair", sort=False):
        iqm: dict[str, dict[str, stats.Interval]] = {}
        poi: dict[str, stats.Interval] = {}
        for r in rows.itertuples():
            interval = stats.Interval(r.point, r.low, r.high)
            if r.statistic == "P(X > Y)":
                poi[tables.metric(r.metric).name] = interval
            else:
                iqm.setdefault(tables.metric(r.metric).name, {})[r.method] = interval
        first = rows.iloc[0]
        out.append(figures.PairAggregate(tuple(str(pair).split(" vs ")), str(first.tasks), int(first.n_tasks), iqm, poi))
    return out


def write_statistics(out: Path, statistics: tables.Statistics, data: ReportData) -> list[Path]:
    """stats_per_task.csv, stats_comparisons.csv, stats_aggregate.csv and statistics.md."""
    paths = []
    for name, frame in (("stats_per_task", statistics.per_task), ("stats_comparisons", statistics.comparisons),
                        ("stats_aggregate", statistics.aggregate)):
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
    if not statistics.aggregate.empty:
        out.append(("Aggregate over tasks (per pair of methods, on their shared tasks; 0 = untrained, 1 = best run)",
                    tables.display(statistics.aggregate, data.meta)))
    return out


def statistics_sections(statistics: tables.Statistics, data: ReportData) -> list[tuple[str, str]]:
    """The statistics as HTML sections."""
    sections = [("How these are computed", f"<p>{escape(tables.METHODS_NOTE)}</p>")]
    sections += [(heading, html.table(frame)) for heading, frame in statistic_frames(statistics, data)]
    if len(sections) == 1:
        sections.append(("No statistics", "<p>No run has a test or a finished training curve yet.</p>"))
    return sections


def protocol_note(data: ReportData, kind: str) -> str:
    """' Test protocol: 10 episodes.' for a figure's caption (the protocol of its kind of test)."""
    text = protocols.summary([p for p in data.protocols if p.kind == kind], labels_of(data))
    return f" Test protocol: {text.split(': ', 1)[1]}." if text else ""


def labels_of(data: ReportData) -> dict[str, str]:
    """Task id → the label figures and tables use."""
    return {t: m.label for t, m in data.meta.items()}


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
