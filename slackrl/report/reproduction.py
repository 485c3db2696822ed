"""REPRODUCTION.md: the slack paper's claims (a)–(f), each measured on one experiment of the database (by default
``paper-tiny``) with the report's statistics, whether it holds at that budget, the report's figures, and how long
the full studies would take from the measured throughput.

Run ``python -m slackrl.report.reproduction --db results/paper-tiny.db`` (``make reproduce`` trains, tests and
then runs it). The page is generated: edit this module, not the page.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
import scipy.stats

from slackrl import __version__
from slackrl.errors import SlackrlError
from slackrl.experiments import Experiment, load_experiments
from slackrl.report import build_report, statistic_frames, stats, tables
from slackrl.report import data as rdata
from slackrl.report.style import method_label
from slackrl.store import results
from slackrl.store.source import Database

ALPHA = 0.05
"""Significance level of every per-task test below (two-sided)."""
HOLDS, DIRECTION_ONLY, FAILS, MISSING = "holds", "direction only", "does not hold", "not shown"
VERDICT_TEXT = {
    HOLDS: "**holds**",
    DIRECTION_ONLY: "**not shown at this budget**: the direction is the paper's on every task, not significant",
    FAILS: "**does not hold** at this budget",
    MISSING: "**not shown**: no data for it yet",
}
REPORT_FIGURES = ("fig2_returns", "fig3_log_pi", "fig4_test_returns", "fig5_action_norm", "fig6_perturbed_returns")
CLUSTER_CORES = (32, 128, 512)
MAX_EPISODE_STEPS = 1000
"""The time limit of the paper's tasks (MuJoCo -v4 and PyBullet *BulletEnv-v0): an episode budget's step bound."""


@dataclass
class TaskRow:
    """One task's numbers for one claim: a short text, whether the paper's direction holds there, a p-value."""

    task: str
    text: str
    direction: bool | None
    p: float = math.nan


@dataclass
class Claim:
    """One of the paper's claims, measured."""

    key: str
    claim: str
    rows: list[TaskRow] = field(default_factory=list)
    verdict: str = MISSING
    note: str = ""

    def measured(self) -> str:
        return "; ".join(f"{r.task}: {r.text}" for r in self.rows) or "—"


# ------------------------------------------------------------------ per-run values
def _by_method(frame: pd.DataFrame, task: str) -> dict[str, np.ndarray]:
    t = frame[frame["task"] == task]
    return {m: stats.finite(t.loc[t["method"] == m, "score"]) for m in ("sac", "slack")}


def _fmt(x: float, digits: int = 3) -> str:
    return tables.fmt(float(x), digits)


def _p_text(p: float, test: str = "Welch p") -> str:
    return f"{test} {_fmt(p, 2)}" if math.isfinite(p) else f"{test} —"


def _verdict(rows: Sequence[TaskRow], needs_significance: bool = True) -> str:
    """holds: the paper's direction on every task (and p < ALPHA on every task when ``needs_significance``)."""
    rows = [r for r in rows if r.direction is not None]
    if not rows:
        return MISSING
    if not all(r.direction for r in rows):
        return FAILS
    if needs_significance and not all(math.isfinite(r.p) and r.p < ALPHA for r in rows):
        return DIRECTION_ONLY
    return HOLDS


def _comparison_row(task: str, label: str, scores: dict[str, np.ndarray], lower_is_claimed: bool,
                    digits: int = 3) -> TaskRow:
    """slack vs sac medians of per-run scores, Welch's p, the direction the paper claims."""
    x, y = scores["slack"], scores["sac"]
    if x.size == 0 or y.size == 0:
        return TaskRow(label, "no runs of both methods", None)
    t, p = stats.welch_t_test(x, y)
    slack_med, sac_med = float(np.median(x)), float(np.median(y))
    direction = slack_med < sac_med if lower_is_claimed else slack_med > sac_med
    return TaskRow(label, f"slack {_fmt(slack_med, digits)} vs SAC {_fmt(sac_med, digits)} "
                          f"(n = {x.size}/{y.size}, {_p_text(p)})", direction, p)


# ------------------------------------------------------------------ the claims
def claim_a(data: rdata.ReportData) -> Claim:
    """SAC's mean ln π sticks near −H* = |A|: its final ln π within ±2ε = ±0.1 |A| of the line on every task."""
    claim = Claim("a", "SAC's mean ln π sticks near −H* = |A|")
    final = rdata.final_episode_values(data, "log_pi", 0.1)
    for task in data.tasks:
        meta = data.meta[task]
        sac = _by_method(final, task)["sac"]
        if sac.size == 0 or not meta.log_pi_lines:
            claim.rows.append(TaskRow(meta.label, "no finished SAC run (or |A| unknown)", None))
            continue
        line = meta.log_pi_lines[0]
        tolerance = 0.1 * (meta.act_dim or abs(line))
        median = float(np.median(sac))
        claim.rows.append(TaskRow(meta.label, f"{_fmt(median)} (−H* = {_fmt(line)}, ±{_fmt(tolerance, 2)}; "
                                              f"range {_fmt(sac.min())}…{_fmt(sac.max())}, n = {sac.size})",
                                  abs(median - line) <= tolerance))
    claim.verdict = _verdict(claim.rows, needs_significance=False)
    claim.note = ("Final ln π: a run's mean episodic ln π of the sampled actions over its last 10 % of episodes, "
                  "median over seeds; 'near' is within 2ε = 0.1 |A| of ln π = −H*.")
    return claim


def claim_b(data: rdata.ReportData) -> Claim:
    """Slack's ln π is clearly lower (final value) and fluctuates more (sd over the second half of training)."""
    claim = Claim("b", "the slack method's mean ln π is clearly lower than SAC's and fluctuates more")
    final = rdata.final_episode_values(data, "log_pi", 0.1)
    spread = rdata.final_episode_values(data, "log_pi", 0.5, statistic="sd")
    for task in data.tasks:
        label = data.meta[task].label
        lower = _comparison_row(task, label, _by_method(final, task), lower_is_claimed=True)
        more = _comparison_row(task, label, _by_method(spread, task), lower_is_claimed=False)
        if lower.direction is None or more.direction is None:
            claim.rows.append(TaskRow(label, "no runs of both methods", None))
            continue
        p = max(lower.p, more.p) if math.isfinite(lower.p) and math.isfinite(more.p) else math.nan
        claim.rows.append(TaskRow(label, f"final ln π {lower.text}; its sd {more.text}",
                                  lower.direction and more.direction, p))
    claim.verdict = _verdict(claim.rows)
    claim.note = ("ln π as in (a); fluctuation: a run's sd of its episodic ln π over the second half of its episodes. "
                  "'Holds' needs both lower and more fluctuating on every task, each with Welch p < 0.05.")
    return claim


def _test_metric_claim(data: rdata.ReportData, key: str, text: str, scores: pd.DataFrame, lower_is_claimed: bool,
                       note: str, skip: Sequence[str] = ()) -> Claim:
    claim = Claim(key, text)
    for task in data.tasks:
        label = data.meta[task].label
        if label in skip or task in skip:
            continue
        claim.rows.append(_comparison_row(task, label, _by_method(scores, task), lower_is_claimed))
    claim.verdict = _verdict(claim.rows)
    claim.note = note
    return claim


def claim_c(data: rdata.ReportData) -> Claim:
    return _test_metric_claim(
        data, "c", "the slack method's test action norm is smaller on every task",
        rdata.run_test_scores(data.tests, "deterministic", "action_norm"), lower_is_claimed=True,
        note="A run's score: the median over its deterministic test episodes of the mean ‖a‖₂/√|A|.")


def claim_d(data: rdata.ReportData) -> Claim:
    """Deterministic tests: better or comparable except HalfCheetahM, i.e. nowhere significantly worse."""
    claim = Claim("d", "deterministic test returns: the slack method better or comparable, except on HalfCheetahM")
    scores = rdata.run_test_scores(data.tests, "deterministic")
    for task in data.tasks:
        label = data.meta[task].label
        if label == "HalfCheetahM":
            continue
        row = _comparison_row(task, label, _by_method(scores, task), lower_is_claimed=False)
        if row.direction is not None:
            worse = not row.direction and math.isfinite(row.p) and row.p < ALPHA
            row.direction = not worse
            row.text += " — " + ("better" if row.p < ALPHA and not worse else "significantly worse" if worse
                                 else "comparable (no significant difference)")
        claim.rows.append(row)
    claim.verdict = _verdict(claim.rows, needs_significance=False)
    n = min((int(v.size) for t in data.tasks for v in _by_method(scores, t).values() if v.size), default=0)
    claim.note = ("A run's score: the median return of its deterministic test episodes. 'Comparable' means no "
                  f"significant difference (Welch p ≥ 0.05), which with {n} seeds per method is weak evidence: "
                  "only large differences could be detected. HalfCheetahM, the paper's exception, is left out.")
    return claim


def claim_e(data: rdata.ReportData, statistics: tables.Statistics) -> Claim:
    claim = _test_metric_claim(
        data, "e", "perturbed tests: the slack method degrades less than SAC",
        rdata.perturbation_drops(data.tests), lower_is_claimed=False,
        note="A run's drop: its perturbed test score minus its deterministic one (medians of the test episodes' "
             "returns; below 0: the perturbation costs return); less negative is less degradation.")
    agg = statistics.aggregate
    poi = agg[(agg["metric"] == "perturbation_drop") & (agg["statistic"] == "P(X > Y)")]
    if not poi.empty:
        row = poi.iloc[0]
        claim.note += (f" Aggregate over {int(row.n_tasks)} tasks: P(slack's drop > SAC's) = "
                       f"{stats.Interval(row.point, row.low, row.high).format()} (95 % stratified-bootstrap CI).")
    return claim


def claim_f(data: rdata.ReportData) -> Claim:
    """Smaller variance across seeds of the deterministic test return (one-sided F test of the variances)."""
    claim = Claim("f", "smaller variance of the test return across seeds for the slack method")
    scores = rdata.run_test_scores(data.tests, "deterministic")
    for task in data.tasks:
        label = data.meta[task].label
        x, y = (_by_method(scores, task)[m] for m in ("slack", "sac"))
        if x.size < 2 or y.size < 2:
            claim.rows.append(TaskRow(label, "fewer than 2 tested seeds of a method", None))
            continue
        sd_x, sd_y = float(x.std(ddof=1)), float(y.std(ddof=1))
        p = math.nan
        if sd_x > 0:
            p = float(scipy.stats.f.sf(sd_y**2 / sd_x**2, y.size - 1, x.size - 1))
        elif sd_y > 0:
            p = 0.0
        claim.rows.append(TaskRow(label, f"sd slack {_fmt(sd_x)} vs SAC {_fmt(sd_y)} (n = {x.size}/{y.size}, "
                                         f"{_p_text(p, 'F-test p')})", sd_x < sd_y, p))
    claim.verdict = _verdict(claim.rows)
    claim.note = ("sd over seeds of the runs' deterministic test scores; p: one-sided F test that SAC's variance is "
                  "larger. With 3 seeds per method the variance ratio must exceed 19 to reach p < 0.05.")
    return claim


def measure_claims(data: rdata.ReportData, statistics: tables.Statistics) -> list[Claim]:
    """Claims (a)–(f) on ``data``."""
    return [claim_a(data), claim_b(data), claim_c(data), claim_d(data), claim_e(data, statistics), claim_f(data)]


# ------------------------------------------------------------------ timing
@dataclass
class Throughput:
    """What the experiment's training took here."""

    env_steps: int
    seconds: float
    cores: int
    test_seconds: float | None

    @property
    def per_second(self) -> float:
        return self.env_steps / self.seconds if self.seconds > 0 else math.nan

    @property
    def per_core(self) -> float:
        return self.per_second / self.cores


def _seconds(start: str, end: str) -> float:
    return (dt.datetime.fromisoformat(end) - dt.datetime.fromisoformat(start)).total_seconds()


def measure_throughput(db: Database, data: rdata.ReportData, cores: int) -> Throughput | None:
    """Member env steps trained per second of wall clock, from the finished runs' start and finish times."""
    finished = data.runs[data.runs["status"] == "finished"]
    if finished.empty or data.episodes.empty:
        return None
    steps = int(data.episodes[data.episodes["run_id"].isin(finished["run_id"])].groupby("run_id")["env_step"].max().sum())
    seconds = _seconds(finished["started_at"].dropna().min(), finished["finished_at"].dropna().max())
    test_seconds = None
    first, last = results.test_set_span(db, finished["run_id"])
    if first and last:
        test_seconds = _seconds(first, last)
    return Throughput(steps, seconds, cores, test_seconds)


def study_steps(experiment: Experiment) -> tuple[int, bool]:
    """Total member env steps of an experiment's runs, and whether it is an upper bound (episode budgets count
    :data:`MAX_EPISODE_STEPS` per episode)."""
    total, bound = 0, False
    for spec in experiment.runs():
        if spec.budget.unit == "steps":
            total += spec.budget.amount
        else:
            total += spec.budget.amount * MAX_EPISODE_STEPS
            bound = True
    return total, bound


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "—"
    if seconds < 60:
        return f"{seconds:.0f} s"
    hours = seconds / 3600
    if hours < 1:
        return f"{seconds / 60:.0f} min"
    if hours < 48:
        return f"{hours:.1f} h"
    return f"{hours / 24:.1f} days"


# ------------------------------------------------------------------ the page
def render(data: rdata.ReportData, claims: Sequence[Claim], statistics: tables.Statistics,
           throughput: Throughput | None, studies: dict[str, Experiment], figures: Sequence[Path], db_label: str,
           page_dir: Path) -> str:
    """The Markdown of REPRODUCTION.md."""
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    revisions = sorted(set(data.runs["git_revision"].dropna()))
    lines = [
        "# Does slackrl reproduce the paper?",
        "",
        f"Generated by `python -m slackrl.report.reproduction` (`make reproduce`) from `{db_label}`, experiment "
        f"`{data.experiment}`, on {stamp} with slackrl {__version__}"
        + (f" (runs trained at {', '.join(r[:10] for r in revisions)})" if revisions else "") + ". Do not edit by hand.",
        "",
        f"**Budget.** {data.description or data.experiment}. Measured: {measured_budget(data)}. The paper trains "
        "2000 episodes per run on six tasks with 12 seeds and tests 100 episodes per run: a claim that does not show "
        "here may still hold at the paper's budget, and one that shows here may still be noise; each row says which.",
        "",
    ]
    counts = tables.run_counts(data)
    if not counts.empty:
        lines += [tables.markdown(counts), ""]
    if data.missing:
        lines += ["Missing data:", ""] + [f"- {note}" for note in data.missing] + [""]
    lines += ["## The claims", "", "| | the paper's claim | measured here | at this budget |", "|---|---|---|---|"]
    for c in claims:
        cells = (c.claim, c.measured(), VERDICT_TEXT[c.verdict])
        lines.append(f"| ({c.key}) | " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    lines += ["", "How each row is measured (p-values two-sided unless stated, significance level 0.05):", ""]
    lines += [f"- ({c.key}) {c.note}" for c in claims]
    lines += ["", "## Figures", "", "From `slackrl report` on the same database (the report folder has them all, "
              "with the statistics and report.html).", ""]
    for path in figures:
        lines.append(f"![{path.stem}]({os.path.relpath(path, page_dir)})")
    lines += ["", "## Statistics", "", tables.METHODS_NOTE, ""]
    for heading, frame in _claim_tables(statistics, data):
        lines += [f"### {heading}", "", tables.markdown(frame), ""]
    lines += _timing_section(throughput, studies)
    return "\n".join(lines).rstrip() + "\n"


def measured_budget(data: rdata.ReportData) -> str:
    """What the runs really had: tasks, seeds per method, budgets, preset, test episodes per test set."""
    budgets = sorted({f"{c['budget']['amount']:,} {c['budget']['unit']}" for c in data.runs["config"]})
    presets = sorted({str(c["train"].get("preset", "?")) for c in data.runs["config"]})
    seeds = data.runs.groupby("method")["seed"].nunique()
    parts = [f"{len(data.tasks)} task{'s' if len(data.tasks) != 1 else ''} "
             f"({', '.join(data.meta[t].label for t in data.tasks)})",
             ", ".join(f"{int(n)} seeds of {method_label(m)}" for m, n in seeds.items()),
             f"{' / '.join(budgets)} per run", f"preset {' / '.join(presets)}"]
    if not data.tests.empty:
        sizes = sorted(set(data.tests.groupby("test_set_id").size()))
        parts.append(f"{' / '.join(map(str, sizes))} test episodes per test set")
    return "; ".join(parts)


def _claim_tables(statistics: tables.Statistics, data: rdata.ReportData) -> list[tuple[str, pd.DataFrame]]:
    wanted = ("test_return", "perturbed_return", "perturbation_drop", "action_norm", "test_log_pi")
    return [(h, f) for h, f in statistic_frames(statistics, data)
            if any(tables.metric(k).title in h for k in wanted) or h.startswith("Aggregate")]


def _timing_section(throughput: Throughput | None, studies: dict[str, Experiment]) -> list[str]:
    lines = ["## How long the full studies take", ""]
    if throughput is None:
        return lines + ["No finished runs: nothing measured yet.", ""]
    lines += [
        f"Measured here: {throughput.env_steps:,} member env steps (training, all runs) in "
        f"{_duration(throughput.seconds)} of wall clock on {throughput.cores} cores: "
        f"{throughput.per_second:.1f} member env steps per second, {throughput.per_core:.2f} per core"
        + (f"; the tests took {_duration(throughput.test_seconds)} more" if throughput.test_seconds else "") + ".",
        "",
        f"| study | member env steps | here ({throughput.cores} cores) | "
        + " | ".join(f"{n} cores" for n in CLUSTER_CORES) + " |",
        "|---|---:|---:|" + "---:|" * len(CLUSTER_CORES),
    ]
    for name, experiment in studies.items():
        steps, bound = study_steps(experiment)
        here = steps / throughput.per_second
        cluster = [steps / (throughput.per_core * n) for n in CLUSTER_CORES]
        mark = "≤ " if bound else ""
        lines.append(f"| {name} | {mark}{steps:,} | {mark}{_duration(here)} | "
                     + " | ".join(mark + _duration(c) for c in cluster) + " |")
    lines += [
        "",
        f"Training only (tests come on top). Episode budgets count {MAX_EPISODE_STEPS} steps per episode, the tasks' "
        "time limit, so those rows are upper bounds. The cluster columns assume each core trains its share at this "
        "machine's per-core rate (one batched group per worker, as here) and perfect scaling; the rate depends on "
        "the tasks' simulators and the members per group, so it is this experiment's mix, not every study's.",
        "",
    ]
    return lines


def write_reproduction(db: str | Path, experiment: str = "paper-tiny", out: str | Path = "REPRODUCTION.md",
                       docs: str | Path = "docs", config: str | Path | None = None, cores: int | None = None,
                       reps: int = stats.DEFAULT_REPS, studies: Sequence[str] = ("paper-small", "paper")) -> Path:
    """Build the report of ``experiment``, copy its figures into ``docs``, write ``out``; return its path."""
    out, docs = Path(out), Path(docs)
    result = build_report(db, experiment, reps=reps)
    data = rdata.load(db, experiment)
    statistics = tables.compute(data, np.random.default_rng(0), reps=reps)
    docs.mkdir(parents=True, exist_ok=True)
    figures = []
    for name in REPORT_FIGURES:
        source = result.out_dir / f"{name}.png"
        if source.is_file():
            target = docs / f"reproduction-{name}.png"
            shutil.copyfile(source, target)
            figures.append(target)
    config_path = Path(config) if config is not None else _default_config()
    known = load_experiments(config_path)
    chosen = {name: known[name] for name in studies if name in known}
    throughput = measure_throughput(db, data, cores or os.cpu_count() or 1)
    page = render(data, measure_claims(data, statistics), statistics, throughput, chosen, figures, str(db),
                  out.resolve().parent)
    kept = kept_block(out)
    out.write_text(page + ("\n" + kept if kept else ""), encoding="utf-8")
    return out


KEPT_BEGIN = "<!-- kept: the robot study, written by benchmarks/impedance.py (make bench-impedance) -->"
KEPT_END = "<!-- /kept -->"
NEW_PAGE_HEAD = """# Does slackrl reproduce the paper?

The claims (a)–(f) are measured by `make reproduce`, which writes this page above the robot study below and keeps
the study; it has not been run since this page was created.
"""


def kept_block(page: str | Path) -> str:
    """The part of an existing page between KEPT_BEGIN and KEPT_END, markers included ('' when there is none)."""
    path = Path(page)
    text = path.read_text(encoding="utf-8") if path.is_file() else ""
    start, end = text.find(KEPT_BEGIN), text.find(KEPT_END)
    return text[start : end + len(KEPT_END)] + "\n" if 0 <= start < end else ""


def write_kept_block(page: str | Path, body: str) -> Path:
    """Put ``body`` between the markers of ``page``, replacing what was there (creating the page if need be)."""
    path = Path(page)
    text = path.read_text(encoding="utf-8") if path.is_file() else NEW_PAGE_HEAD
    old = kept_block(path)
    block = f"{KEPT_BEGIN}\n{body.strip()}\n{KEPT_END}\n"
    text = text.replace(old, block) if old else text.rstrip() + "\n\n" + block
    path.write_text(text, encoding="utf-8")
    return path


def _default_config() -> Path:
    local = Path("experiments.toml")
    if local.is_file():
        return local
    from importlib import resources

    return Path(str(resources.files("slackrl") / "experiments.toml"))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write REPRODUCTION.md: the paper's claims measured on one experiment.")
    parser.add_argument("--db", default="results/paper-tiny.db", help="results database (default: %(default)s)")
    parser.add_argument("--experiment", default="paper-tiny", help="experiment to measure (default: %(default)s)")
    parser.add_argument("--out", default="REPRODUCTION.md", help="page to write (default: %(default)s)")
    parser.add_argument("--docs", default="docs", help="folder for the page's figures (default: %(default)s)")
    parser.add_argument("--config", default=None, help="experiments.toml with the studies to time (default: ./ or bundled)")
    parser.add_argument("--cores", type=int, default=None, help="cores the experiment trained on (default: this machine's)")
    args = parser.parse_args(argv)
    try:
        path = write_reproduction(args.db, args.experiment, args.out, args.docs, args.config, args.cores)
    except SlackrlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
