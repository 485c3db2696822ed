"""The report's figures in the paper's order (1–6, then the extras), one small function per figure: the report's
inputs in, a figure (or the reason there is none) out. ``build_report`` draws each and saves it; nothing here
writes a file."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from slackrl.report import condition_table, figures, protocols, stats, tables
from slackrl.report import data as rdata
from slackrl.report.data import ReportData, labels_of

Scores = dict[str, dict[str, np.ndarray]]
"""Per task, per method: one score per run."""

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


@dataclass(frozen=True)
class Inputs:
    """Everything the figures are drawn from."""

    data: ReportData
    x: str
    """'episodes' or 'steps' on the curves' x axis."""
    smooth: int
    kind: str
    """'box' or 'violin' for the test figures."""
    deterministic: Scores
    perturbed: Scores
    perturbation_ps: dict[str, list[float]]
    """Per task, the perturbation probabilities its perturbed tests used."""
    bounds: dict[str, tuple[float, float]]
    """Per task, the min and max over both kinds of test: the shared scale of Figs. 4 and 6."""
    pairs: list[figures.PairAggregate]
    table1: pd.DataFrame
    delta_loss_curves: Mapping[str, object] | None

    @property
    def have_curves(self) -> bool:
        return not self.data.episodes.empty

    @property
    def smooth_note(self) -> str:
        return f" Curves smoothed by a trailing mean over {self.smooth} episodes." if self.smooth > 1 else ""


@dataclass(frozen=True)
class Drawn:
    """A figure, and what its caption adds for this report."""

    figure: Figure
    caption_extra: str = ""


Outcome = Drawn | str | None
"""A figure; or a note for the report's 'not shown' list; or None when the figure does not apply, silently."""


def inputs(data: ReportData, statistics: tables.Statistics, x: str, smooth: int, kind: str,
           delta_loss_curves: Mapping[str, object] | None) -> Inputs:
    """The figures' inputs from the report's data and statistics."""
    det = rdata.by_task(rdata.run_test_scores(data.tests, "deterministic"), data.tasks, data.methods)
    perturbed_frame = rdata.run_test_scores(data.tests, "perturbed")
    pert = rdata.by_task(perturbed_frame, data.tasks, data.methods)
    bounds = {t: b for t in data.tasks if (b := stats.min_max_bounds(det.get(t, {}), pert.get(t, {}))) is not None}
    ps = {t: sorted(set(perturbed_frame.loc[perturbed_frame["task"] == t, "p"])) for t in pert}
    table1 = condition_table.table(data.tests, condition_table.listed_conditions(data.runs))
    return Inputs(data, x, smooth, kind, det, pert, ps, bounds, aggregate_pairs(statistics.aggregate), table1,
                  delta_loss_curves)


def aggregate_pairs(estimates: Sequence[tables.AggregateEstimate]) -> list[figures.PairAggregate]:
    """The aggregate estimates as one ``PairAggregate`` per pair of methods, in their order."""
    by_pair: dict[tuple[str, ...], list[tables.AggregateEstimate]] = {}
    for e in estimates:
        by_pair.setdefault(e.pair, []).append(e)
    out = []
    for pair, rows in by_pair.items():
        iqm: dict[str, dict[str, stats.Interval]] = {}
        poi: dict[str, stats.Interval] = {}
        for e in rows:
            name = tables.metric(e.metric).name
            if e.statistic == "prob_improvement":
                poi[name] = e.interval
            else:
                iqm.setdefault(name, {})[e.method] = e.interval
        out.append(figures.PairAggregate(pair, ", ".join(rows[0].tasks), rows[0].n_tasks, iqm, poi))
    return out


def protocol_note(data: ReportData, kind: str) -> str:
    """' Test protocol: 10 episodes.' for a figure's caption (the protocol of its kind of test)."""
    text = protocols.summary([p for p in data.protocols if p.kind == kind], labels_of(data))
    return f" Test protocol: {text.split(': ', 1)[1]}." if text else ""


def fig1_delta_loss(i: Inputs) -> Outcome:
    return Drawn(figures.delta_loss_figure(i.delta_loss_curves)) if i.delta_loss_curves else None


def fig2_returns(i: Inputs) -> Outcome:
    if not i.have_curves:
        return "Figs. 2 and 3 not drawn: no training episodes recorded yet"
    return Drawn(figures.returns_figure(i.data, i.x, i.smooth), i.smooth_note)


def fig3_log_pi(i: Inputs) -> Outcome:
    return Drawn(figures.log_pi_figure(i.data, i.x, i.smooth), i.smooth_note) if i.have_curves else None


def fig4_test_returns(i: Inputs) -> Outcome:
    if not i.deterministic:
        return "Figs. 4 and 5 not drawn: no deterministic tests yet (run `slackrl eval`)"
    return Drawn(figures.score_figure(i.data, i.deterministic, f"Deterministic test return, {SHARED_SCALE}",
                                      normalise=True, kind=i.kind, bounds=i.bounds),
                 protocol_note(i.data, "deterministic"))


def _test_values(i: Inputs, column: str, discrete: bool, ylabel: str) -> Outcome:
    """A Fig. 5 panel set: ``column`` of the deterministic tests, on the tasks with discrete (or Box) actions."""
    tasks = rdata.tasks_of_kind(i.data, discrete)
    if not i.deterministic or not tasks:
        return None
    values = rdata.by_task(rdata.run_test_scores(i.data.tests, "deterministic", column), tasks, i.data.methods)
    return Drawn(figures.score_figure(i.data, values, ylabel, kind=i.kind, tasks=tasks))


def fig5_action_norm(i: Inputs) -> Outcome:
    return _test_values(i, "action_norm", False, "Action norm ‖a‖₂/√|A|")


def fig5_entropy(i: Inputs) -> Outcome:
    return _test_values(i, "entropy", True, "Entropy of π(·|s)")


def fig6_perturbed_returns(i: Inputs) -> Outcome:
    if not i.perturbed:
        return "Fig. 6 not drawn: no perturbed tests yet (run `slackrl eval --perturb`)"

    def p_title(meta: rdata.TaskMeta) -> str:
        values = i.perturbation_ps.get(meta.task)
        return f"{meta.label}: perturbation probability {', '.join(f'{v:g}' for v in values)}" if values else meta.label

    return Drawn(figures.score_figure(i.data, i.perturbed, f"Perturbed test return, {SHARED_SCALE}", normalise=True,
                                      kind=i.kind, title=p_title, bounds=i.bounds),
                 protocol_note(i.data, "perturbed"))


def _recorded(i: Inputs, column: str) -> bool:
    return i.have_curves and column in i.data.episodes and bool(i.data.episodes[column].notna().any())


def extra_alpha(i: Inputs) -> Outcome:
    return Drawn(figures.alpha_figure(i.data, i.x, i.smooth), i.smooth_note) if _recorded(i, "alpha") else None


def extra_delta(i: Inputs) -> Outcome:
    if not i.have_curves:
        return None
    if not _recorded(i, "delta"):
        return "Δ figure not drawn: no slack run recorded Δ"
    return Drawn(figures.delta_figure(i.data, i.x, i.smooth), i.smooth_note)


def _dof(column: str) -> Callable[[Inputs], Outcome]:
    def draw(i: Inputs) -> Outcome:
        return Drawn(figures.dof_figure(i.data, column, i.x, i.smooth), i.smooth_note) if _recorded(i, column) else None

    return draw


def extra_aggregate(i: Inputs) -> Outcome:
    if not i.pairs:
        return None
    return Drawn(figures.aggregate_figure(i.pairs, [tables.metric(k).name for k in ("perturbation_drop",)]))


def fig_test_episode(i: Inputs) -> Outcome:
    if i.table1.empty:
        return None
    shown = condition_table.traced_episodes(i.data.traces, i.table1)
    return Drawn(figures.trace_figure(shown, str(i.table1["test"].iloc[0]))) if shown else None


FIGURES: dict[str, Callable[[Inputs], Outcome]] = {
    "fig1_delta_loss": fig1_delta_loss,
    "fig2_returns": fig2_returns,
    "fig3_log_pi": fig3_log_pi,
    "fig4_test_returns": fig4_test_returns,
    "fig5_action_norm": fig5_action_norm,
    "fig5_entropy": fig5_entropy,
    "fig6_perturbed_returns": fig6_perturbed_returns,
    "extra_alpha": extra_alpha,
    "extra_delta": extra_delta,
    "extra_nu_optimizer": _dof("nu_optimizer"),
    "extra_nu_target": _dof("nu_target"),
    "extra_aggregate": extra_aggregate,
    "fig_test_episode": fig_test_episode,
}
"""Each figure's key (its file name and caption) and how it is drawn, in the report's order."""
