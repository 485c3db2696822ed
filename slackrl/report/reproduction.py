"""REPRODUCTION.md: the slack paper's claims measured on one experiment of the database (by default ``paper-tiny``)
and judged on one scale (:mod:`slackrl.report.claims`), the report's figures, the data it was measured on, and how
long the full studies would take from the measured throughput.

``slackrl reproduce --db results/paper-tiny.db`` writes it (``make reproduce`` trains and tests first). The data the
claims come from ships beside the page (``docs/reproduction/``: the exported runs, episodes and tests and the
experiment's definition), so that anyone can recompute the claims table from it: :func:`claims_from_shipped_data`.
The page is generated: edit this module, not the page.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from slackrl import __version__
from slackrl.experiments import Experiment, experiments_file, load_experiments
from slackrl.export import export_tables, read_tables
from slackrl.files.atomic import write_atomic
from slackrl.report import build_report, statistic_frames, stats, tables
from slackrl.report import data as rdata
from slackrl.report.claims import SCALE, Claim, Verdict, measure_claims
from slackrl.report.style import method_label
from slackrl.store import results
from slackrl.store.source import Database

REPORT_FIGURES = ("fig1_delta_loss", "fig2_returns", "fig3_log_pi", "fig4_test_returns", "fig5_action_norm",
                  "fig6_perturbed_returns", "extra_nu_optimizer", "extra_nu_target")
CLUSTER_CORES = (32, 128, 512)
MAX_EPISODE_STEPS = 1000
"""The time limit of the paper's tasks (MuJoCo -v4 and PyBullet *BulletEnv-v0): an episode budget's step bound."""
PAPER_EPISODES = 2000
"""Training episodes per run in the paper."""
EXPERIMENT_FILE = "experiment.json"
"""Beside the exported tables: the experiment's name, description and definition."""
CLAIMS_BEGIN = "<!-- claims: recomputed from docs/reproduction/ by the test suite -->"
CLAIMS_END = "<!-- /claims -->"

VERDICT_TEXT = {
    Verdict.HOLDS: "**holds**",
    Verdict.DIRECTION_ONLY: "**direction only**",
    Verdict.NO_SIGN: "**no sign**",
    Verdict.CONTRADICTED: "**contradicted**",
    Verdict.NOT_SCORED: "**not scored**",
    Verdict.NO_DATA: "**no data**",
}
SCALE_TEXT = (
    "Every claim is judged on one scale, per task and then overall: **holds** (the paper's direction, significant at "
    "p < 0.05), **direction only** (the paper's direction, not significant), **no sign** (the other direction, not "
    "significant), **contradicted** (the other direction, significant). A claim's overall verdict is its weakest "
    "task's: the paper states each for every task. A task whose data cannot carry a claim is **not scored**, with "
    "the reason. With 3 seeds per method only large effects can be significant: *direction only* and *no sign* are "
    "weak evidence either way."
)
CORRECTIONS = (
    "- **SAC's ln π.** The paper writes that SAC's ln π is \"stuck to −|A|\". With its H* = −|A| the constraint "
    "E[−ln π] ≥ H* binds at ln π = −H* = +|A|, and α stops moving where the batch mean of ln π equals −H*; that is "
    "what (a) tests and what Fig. 3's dashed line marks. The same sentence says the equality constraint is satisfied, "
    "so −|A| is a sign slip.",
    "- **Eq. (12)'s switch.** The typeset condition reads Δ(s) > ε, while the text and Fig. 1 (an equilibrium at "
    "e = −ε) switch on the constraint error |e| = |ln π + H* + Δ| > ε. slackrl follows the text (`slack_switch = "
    "\"error\"`); the literal reading is the option `\"delta\"` (the `ablation` experiment compares them).",
)


# ------------------------------------------------------------------ the claims section
def claims_section(data: rdata.ReportData) -> list[str]:
    """The claims table and how each row is measured: a pure function of ``data`` (no bootstrap, no clock)."""
    claims = measure_claims(data)
    lines = [CLAIMS_BEGIN, "", SCALE_TEXT, "", "| | the paper's claim | measured here, per task | overall |",
             "|---|---|---|---|"]
    for c in claims:
        cells = (c.claim, c.measured(), VERDICT_TEXT[c.verdict])
        lines.append(f"| ({c.key}) | " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    lines += ["", "How each row is measured (p-values two-sided unless stated):", ""]
    lines += [f"- ({c.key}) {c.note}" for c in claims]
    lines += ["", _tally(claims), "", CLAIMS_END]
    return lines


def _tally(claims: Sequence[Claim]) -> str:
    counts = {v: sum(c.verdict is v for c in claims) for v in (*SCALE, Verdict.NOT_SCORED, Verdict.NO_DATA)}
    return "Overall: " + ", ".join(f"{n} {v.value}" for v, n in counts.items() if n) + f" of {len(claims)} claims."


def shipped_data(folder: str | Path) -> rdata.ReportData:
    """The report's data rebuilt from what :func:`ship_data` wrote into ``folder``."""
    folder = Path(folder)
    experiment = json.loads((folder / EXPERIMENT_FILE).read_text(encoding="utf-8"))
    frames = read_tables(folder)
    return rdata.assemble(experiment["name"], experiment["description"], experiment["config"], frames["runs"],
                          frames["episodes"], frames["tests"])


def claims_from_shipped_data(folder: str | Path) -> list[str]:
    """The claims section recomputed from the shipped tables alone."""
    return claims_section(shipped_data(folder))


def ship_data(db: Database, data: rdata.ReportData, folder: str | Path) -> list[Path]:
    """Export the runs, episodes and tests the page is measured on (no checkpoints, no policies) as CSV, with the
    experiment's definition, into ``folder``; return the files written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frames = export_tables(db, data.experiment)
    ids = set(data.runs["run_id"])
    written = []
    for name, frame in frames.items():
        frame = frame[frame["run_id"].isin(ids)]
        if name == "runs":
            frame = frame.drop(columns=["checkpoint_path", "checkpoint_episode", "policy_path"])
        path = folder / f"{name}.csv"
        write_atomic(path, frame.to_csv(index=False).encode("utf-8"), folder_named=True)
        written.append(path)
    path = folder / EXPERIMENT_FILE
    definition = {"name": data.experiment, "description": data.description, "config": data.config}
    write_atomic(path, (json.dumps(definition, indent=1, sort_keys=True) + "\n").encode("utf-8"), folder_named=True)
    return [*written, path]


# ------------------------------------------------------------------ budget and learning stage
def budget_fraction(data: rdata.ReportData) -> str:
    """Env steps per run against the paper's 2000 episodes of the task's length, and where in learning the runs are
    (their final training returns)."""
    parts = []
    final = rdata.final_train_returns(data)
    for task in data.tasks:
        task_runs = data.runs[data.runs["task"] == task]
        budgets = {(c["budget"]["unit"], int(c["budget"]["amount"])) for c in task_runs["config"]}
        steps = [amount if unit == "steps" else amount * MAX_EPISODE_STEPS for unit, amount in budgets]
        fraction = ", ".join(f"{s / (PAPER_EPISODES * MAX_EPISODE_STEPS):.1%}" for s in sorted(steps))
        returns = final[final["task"] == task]
        stage = "; ".join(f"{method_label(m)} {tables.fmt(g['score'].min(), 3)}–{tables.fmt(g['score'].max(), 3)}"
                          for m, g in returns.groupby("method"))
        parts.append(f"{data.meta[task].label}: {fraction} of the paper's {PAPER_EPISODES} episodes × "
                     f"{MAX_EPISODE_STEPS} steps, final training returns {stage or '—'}")
    return "; ".join(parts)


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
    first, last = results.test_set_span(db, [int(r) for r in finished["run_id"]])
    test_seconds = _seconds(first, last) if first and last else None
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
@dataclass(frozen=True)
class PageInputs:
    """What the page shows besides the data: statistics, timing, figures and where things live."""

    statistics: tables.Statistics
    throughput: Throughput | None
    studies: Mapping[str, Experiment]
    figures: Sequence[Path]
    db_label: str
    page_dir: Path
    data_dir: Path


def render(data: rdata.ReportData, inputs: PageInputs) -> str:
    """The Markdown of REPRODUCTION.md."""
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    revisions = sorted(set(data.runs["git_revision"].dropna()))
    shipped = os.path.relpath(inputs.data_dir, inputs.page_dir)
    lines = [
        "# Does slackrl reproduce the paper?",
        "",
        f"Generated by `slackrl reproduce` (`make reproduce`) from `{inputs.db_label}`, experiment "
        f"`{data.experiment}`, on {stamp} with slackrl {__version__}"
        + (f" (runs trained at {', '.join(r[:10] for r in revisions)})" if revisions else "") + ". Do not edit by hand.",
        "",
        f"**Budget.** {data.description or data.experiment}. Measured: {measured_budget(data)}. The paper trains "
        f"{PAPER_EPISODES} episodes per run on six tasks with 12 seeds and tests 100 episodes per run. Here: "
        f"{budget_fraction(data)}. A claim that does not show here may still hold at the paper's budget, and one that "
        "shows here may still be noise.",
        "",
        f"**The data.** `{shipped}/` holds the runs, training episodes and tests this page is measured on "
        f"(`slackrl export --format csv` of them, without checkpoints or policies) and `{EXPERIMENT_FILE}`, the "
        "experiment's definition; `slackrl.report.reproduction.claims_from_shipped_data` recomputes the claims table "
        "from those files alone, and the test suite checks that it equals the table below.",
        "",
    ]
    counts = tables.run_counts(data)
    if not counts.empty:
        lines += [tables.markdown(counts), ""]
    if data.missing:
        lines += ["Missing data:", ""] + [f"- {note}" for note in data.missing] + [""]
    lines += ["## The claims", ""] + claims_section(data) + [""]
    lines += ["## Where slackrl corrects the paper", "", *CORRECTIONS, ""]
    lines += ["## Figures", "", "From `slackrl report` on the same database (the report folder has them all, "
              "with the statistics and report.html).", ""]
    for path in inputs.figures:
        lines.append(f"![{path.stem}]({os.path.relpath(path, inputs.page_dir)})")
    lines += ["", "## Statistics", "", tables.METHODS_NOTE, ""]
    for heading, frame in _claim_tables(inputs.statistics, data):
        lines += [f"### {heading}", "", tables.markdown(frame), ""]
    lines += _timing_section(inputs.throughput, dict(inputs.studies))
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


def write_reproduction(db: Database, experiment: str = "paper-tiny", out: str | Path = "REPRODUCTION.md",
                       docs: str | Path = "docs", config: str | Path | None = None, cores: int | None = None,
                       reps: int = stats.DEFAULT_REPS, studies: Sequence[str] = ("paper-small", "paper"),
                       data_dir: str | Path | None = None,
                       delta_loss_curves: Mapping[str, object] | None = None) -> Path:
    """Build the report of ``experiment``, copy its figures into ``docs``, ship its data into ``data_dir`` (default
    ``docs/reproduction``), write ``out``; return its path. ``delta_loss_curves``: Fig. 1's data (the caller computes
    it, as for ``build_report``)."""
    out, docs = Path(out), Path(docs)
    data_dir = Path(data_dir) if data_dir is not None else docs / "reproduction"
    result = build_report(db, experiment, reps=reps, delta_loss_curves=delta_loss_curves)
    data = rdata.load(db, experiment)
    statistics = tables.compute(data, np.random.default_rng(0), reps=reps)
    docs.mkdir(parents=True, exist_ok=True)
    figures = []
    for name in REPORT_FIGURES:
        source = result.out_dir / f"{name}.png"
        if source.is_file():
            target = docs / f"reproduction-{name}.png"
            write_atomic(target, source.read_bytes(), folder_named=True)
            figures.append(target)
    config_path = experiments_file(config)
    known = load_experiments(config_path)
    chosen = {name: known[name] for name in studies if name in known}
    ship_data(db, data, data_dir)
    inputs = PageInputs(statistics, measure_throughput(db, data, cores or os.cpu_count() or 1), chosen, figures,
                        str(db), out.resolve().parent, data_dir.resolve())
    page = render(data, inputs)
    kept = kept_block(out)
    write_atomic(out, (page + ("\n" + kept if kept else "")).encode("utf-8"), folder_named=True)
    return out


KEPT_BEGIN = "<!-- kept: the robot study, written by benchmarks/impedance.py (make bench-impedance) -->"
KEPT_END = "<!-- /kept -->"
NEW_PAGE_HEAD = """# Does slackrl reproduce the paper?

The paper's claims are measured by `make reproduce`, which writes this page above the robot study below and keeps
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
    write_atomic(path, text.encode("utf-8"), folder_named=True)
    return path


