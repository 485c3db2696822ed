"""Figures of the report: axes-in → axes-out plotting functions, and builders of the paper's Figs. 2–6.

Figures are made with :class:`matplotlib.figure.Figure` directly (the Agg canvas, no pyplot state, never a
window), so building a report does not touch the caller's matplotlib backend. A method keeps its colour and
label in every figure (:data:`METHOD_COLORS`, :data:`METHOD_LABELS`); per-task figures put one panel per task
with the simulators as rows (MuJoCo, PyBullet, then any others), as in the paper.
"""

from __future__ import annotations

import io
import math
import textwrap
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import FuncFormatter, MaxNLocator

from slackrl.files.atomic import write_atomic
from slackrl.report import data as rdata
from slackrl.report import style
from slackrl.report.stats import Interval, min_max_normalize
from slackrl.report.style import REFERENCE_COLOR, method_color


def plain(text: str) -> str:
    """``text`` shown as written, not read as mathtext: a task or method name from experiments.toml or the database
    may hold '$' (``$\\frac{$`` would make matplotlib fail)."""
    return str(text).replace("$", r"\$")


def method_label(method: str) -> str:
    """The method's display label (:func:`slackrl.report.style.method_label`) as plain text."""
    return plain(style.method_label(method))


STYLE: dict[str, object] = {
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "legend.fontsize": 9,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "lines.linewidth": 1.4,
    "savefig.dpi": 200,
    "figure.dpi": 100,
    "pdf.fonttype": 42,
    "svg.fonttype": "none",
}
PANEL_SIZE = (2.45, 1.85)
"""Inches per panel: three panels per row make a 7.4 in (two-column) figure at 8–9 pt fonts."""
MIN_WIDTH = 3.4
"""A one-panel figure is a one-column figure (room for the legend)."""


def new_figure(figsize: tuple[float, float]) -> Figure:
    """A constrained-layout figure on an Agg canvas (no pyplot, no GUI)."""
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _steps_formatter(value: float, _pos: int) -> str:
    for unit, scale in (("M", 1e6), ("k", 1e3)):
        if abs(value) >= scale:
            return f"{value / scale:g}{unit}"
    return f"{value:g}"


# ------------------------------------------------------------------ axes-level plots
def plot_curves(ax: Axes, x: np.ndarray, runs: Mapping[str, np.ndarray], logy: bool = False) -> Axes:
    """Median over runs with an interquartile band, per method; ``runs[m]`` is (runs, len(x)) with NaN gaps."""
    for method, values in runs.items():
        values = np.asarray(values, dtype=np.float64)
        if values.size == 0 or not np.isfinite(values).any():
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns are simply not drawn
            median = np.nanmedian(values, axis=0)
            low, high = np.nanpercentile(values, [25, 75], axis=0)
        color = method_color(method)
        ax.plot(x, median, color=color, label=method_label(method))
        if values.shape[0] > 1:
            ax.fill_between(x, low, high, color=color, alpha=0.22, linewidth=0)
    if logy:
        positive = [v[np.isfinite(v)] for v in runs.values()]
        if positive and all((p > 0).all() for p in positive) and any(p.size for p in positive):
            ax.set_yscale("log")
    return ax


def plot_hline(ax: Axes, y: float, color: str = REFERENCE_COLOR) -> Axes:
    """A dashed horizontal reference line."""
    ax.axhline(y, color=color, linestyle="--", linewidth=1.0, zorder=1)
    return ax


def plot_scores(ax: Axes, scores: Mapping[str, np.ndarray], methods: Sequence[str], kind: str = "box",
                rng: np.random.Generator | None = None) -> Axes:
    """Box (or violin) plot per method with every run's score drawn as a jittered point.

    ``methods`` fixes the slot of each method, so a method sits at the same x in every panel; a method without
    scores leaves its slot empty (marked 'no data').
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    for i, method in enumerate(methods):
        values = np.asarray(scores.get(method, []), dtype=np.float64)
        values = values[np.isfinite(values)]
        color = method_color(method)
        if values.size == 0:
            ax.text(i, 0.5, "no data", transform=ax.get_xaxis_transform(), ha="center", va="center",
                    fontsize=8, color=REFERENCE_COLOR)
            continue
        if kind == "violin" and values.size >= 2 and np.ptp(values) > 0:
            parts = ax.violinplot(values, positions=[i], widths=0.7, showextrema=False)
            for body in parts["bodies"]:
                body.set_facecolor(color)
                body.set_edgecolor(color)
                body.set_alpha(0.25)
            ax.hlines(np.median(values), i - 0.2, i + 0.2, color=color, linewidth=2)
        else:
            ax.boxplot(values, positions=[i], widths=0.5, showfliers=False, patch_artist=True,
                       boxprops=dict(facecolor=color + "40", edgecolor=color, linewidth=1.2),
                       medianprops=dict(color=color, linewidth=2), whiskerprops=dict(color=color),
                       capprops=dict(color=color))
        jitter = rng.uniform(-0.13, 0.13, size=values.size) if values.size > 1 else np.zeros(1)
        ax.scatter(i + jitter, values, s=14, color=color, edgecolor="white", linewidth=0.5, zorder=3)
    ax.set_xlim(-0.6, len(methods) - 0.4)
    ax.set_xticks(range(len(methods)))
    counts = [np.isfinite(np.asarray(scores.get(m, []), dtype=float)).sum() for m in methods]
    ax.set_xticklabels([f"{textwrap.fill(method_label(m), 16)}\nn={n}" for m, n in zip(methods, counts)])
    ax.grid(axis="x", visible=False)
    return ax


def plot_intervals(ax: Axes, intervals: Mapping[str, Interval], methods: Sequence[str]) -> Axes:
    """Point estimates with CIs as horizontal bars, one row per method (rliable's interval-estimate plot)."""
    for i, method in enumerate(methods):
        iv = intervals.get(method)
        if iv is None or not math.isfinite(iv.point):
            continue
        color = method_color(method)
        if math.isfinite(iv.low) and math.isfinite(iv.high):
            ax.barh(i, iv.high - iv.low, left=iv.low, height=0.5, color=color, alpha=0.35)
        ax.vlines(iv.point, i - 0.3, i + 0.3, color=color, linewidth=2)
        ax.plot(iv.point, i, "o", color=color, markersize=4)
    ax.set_yticks(range(len(methods)))
    ax.set_yticklabels([method_label(m) for m in methods])
    ax.set_ylim(-0.6, len(methods) - 0.4)
    ax.invert_yaxis()
    ax.grid(axis="y", visible=False)
    return ax


def _empty(ax: Axes, text: str = "no data") -> Axes:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=8, color=REFERENCE_COLOR)
    ax.set_xticks([])
    ax.set_yticks([])
    return ax


# ------------------------------------------------------------------ figure layout
def row_label(fig: Figure, text: str, fontsize: float = 9) -> None:
    """The figure's shared y label, wrapped onto as many lines as the figure's height needs (a label longer than
    the figure is tall would run off the picture)."""
    per_line = max(20, int(fig.get_figheight() * 72 / (0.7 * fontsize)))
    fig.supylabel(textwrap.fill(text, per_line), fontsize=fontsize)


def task_grid(tasks: Sequence[str], meta: Mapping[str, rdata.TaskMeta]) -> tuple[Figure, dict[str, Axes]]:
    """A figure with one panel per task, one row per simulator (MuJoCo, PyBullet, Other); extra cells hidden."""
    rows = [[t for t in tasks if meta[t].simulator == sim] for sim in rdata.SIMULATORS]
    rows = [r for r in rows if r]
    ncols = max(len(r) for r in rows)
    fig = new_figure((max(PANEL_SIZE[0] * ncols, MIN_WIDTH), PANEL_SIZE[1] * len(rows) + 0.45))
    grid = np.atleast_2d(fig.subplots(len(rows), ncols, squeeze=False))
    axes: dict[str, Axes] = {}
    for r, row in enumerate(rows):
        for c in range(ncols):
            ax = grid[r, c]
            if c < len(row):
                axes[row[c]] = ax
                if c == 0 and len(rows) > 1:
                    ax.set_ylabel(meta[row[c]].simulator, fontweight="bold")
            else:
                ax.set_visible(False)
    return fig, axes


def add_legend(fig: Figure, methods: Iterable[str], extra: Sequence[tuple[object, str]] = ()) -> None:
    """One legend above the panels: each method's colour and label (and any reference lines)."""
    handles = [Patch(facecolor=method_color(m), edgecolor=method_color(m), label=method_label(m)) for m in methods]
    handles += [h for h, _ in extra]
    labels = [method_label(m) for m in methods] + [label for _, label in extra]
    if not handles:  # nothing drawn (e.g. only warm-up episodes, whose ln π is not recorded)
        return
    wide = fig.get_figwidth() >= 1.7 * len(handles) + 1.0
    fig.legend(handles, labels, loc="outside upper center", ncol=len(handles) if wide else min(2, len(handles)),
               frameon=False)


def _reference_handle(label: str) -> tuple[Line2D, str]:
    return Line2D([], [], color=REFERENCE_COLOR, linestyle="--", linewidth=1.0), label


# ------------------------------------------------------------------ figure builders
def curve_figure(data: rdata.ReportData, column: str, ylabel: str, x: str = "episodes", smooth: int = 1,
                 logy: bool = False, title: Callable[[rdata.TaskMeta], str] | None = None,
                 lines: Callable[[rdata.TaskMeta], Sequence[float]] | None = None, line_label: str = "",
                 empty_text: str = "no data") -> Figure:
    """Training curves of one episode column per task: median over seeds and interquartile band per method."""
    with matplotlib.rc_context(STYLE):
        fig, axes = task_grid(data.tasks, data.meta)
        drawn_lines = False
        drawn: set[str] = set()
        for task, ax in axes.items():
            meta = data.meta[task]
            ax.set_title(title(meta) if title else plain(meta.label))
            grid, runs = rdata.curves(data.episodes, task, column, x=x, smooth=smooth)
            runs = {m: v for m, v in runs.items() if np.isfinite(v).any()}
            if not runs:
                _empty(ax, empty_text)
                continue
            plot_curves(ax, grid, runs, logy=logy)
            drawn.update(runs)
            for y in (lines(meta) if lines else ()):
                plot_hline(ax, y)
                drawn_lines = True
            if x == "steps":
                ax.xaxis.set_major_formatter(FuncFormatter(_steps_formatter))
            else:
                ax.xaxis.set_major_locator(MaxNLocator(nbins="auto", steps=[1, 2, 5, 10], integer=True))
        fig.supxlabel("Episode" if x == "episodes" else "Environment step", fontsize=9)
        row_label(fig, ylabel)
        add_legend(fig, [m for m in data.methods if m in drawn],
                   [_reference_handle(line_label)] if drawn_lines and line_label else ())
    return fig


def returns_figure(data: rdata.ReportData, x: str = "episodes", smooth: int = 1) -> Figure:
    """Fig. 2: learning curves of the training return (sampled actions)."""
    return curve_figure(data, "episode_return", "Training return R", x=x, smooth=smooth)


def log_pi_figure(data: rdata.ReportData, x: str = "episodes", smooth: int = 1) -> Figure:
    """Fig. 3: episodic mean ln π with the line ln π = −H* (= |A| for H* = −|A|); titles carry |A|. For discrete
    actions ln π is the exact Σ_a π ln π of each state, −H(π(·|s))."""
    def title(meta: rdata.TaskMeta) -> str:
        if meta.act_dim is None:
            return plain(meta.label)
        return f"{plain(meta.label)}  (|A| = {meta.act_dim}{' actions' if meta.discrete else ''})"

    return curve_figure(data, "log_pi", "Episodic mean ln π", x=x, smooth=smooth, title=title,
                        lines=lambda meta: meta.log_pi_lines, line_label="ln π = −H*")


def alpha_figure(data: rdata.ReportData, x: str = "episodes", smooth: int = 1) -> Figure:
    """Extra: the temperature α over training (log scale)."""
    return curve_figure(data, "alpha", "Temperature α", x=x, smooth=smooth, logy=True)


def delta_figure(data: rdata.ReportData, x: str = "episodes", smooth: int = 1) -> Figure:
    """Extra: the mean slack Δ over training, with its upper bound Δ̄ where known: |A| ln 2 − H* (continuous
    actions) or ln |A| − H* (discrete)."""
    def bounds(meta: rdata.TaskMeta) -> list[float]:
        if meta.act_dim is None:
            return []
        top = math.log(meta.act_dim) if meta.discrete else meta.act_dim * math.log(2)
        return [top + line for line in meta.log_pi_lines]  # −H* = line

    kinds = {data.meta[t].discrete for t in data.tasks}
    top = {(False,): "|A| ln 2", (True,): "ln |A|"}.get(tuple(kinds), "|A| ln 2 or ln |A|")  # per kind of task
    return curve_figure(data, "delta", "Mean slack Δ", x=x, smooth=smooth, lines=bounds,
                        line_label=rf"$\bar{{\Delta}}$ = {top} − H*", empty_text="no Δ (no slack runs)")


DOF_LABELS = {"nu_optimizer": "AdaTerm's ν (median over tensors)", "nu_target": "Target rule's ν (median over critics)"}


def dof_figure(data: rdata.ReportData, column: str, x: str = "episodes", smooth: int = 1) -> Figure:
    """Extra: a run's degrees of freedom ν over training, of AdaTerm (``nu_optimizer``) or of the AT-/CAT-soft target
    rule (``nu_target``)."""
    return curve_figure(data, column, DOF_LABELS[column], x=x, smooth=smooth, empty_text="no ν recorded")


def score_figure(data: rdata.ReportData, scores: Mapping[str, Mapping[str, np.ndarray]], ylabel: str,
                 normalise: bool = False, kind: str = "box",
                 title: Callable[[rdata.TaskMeta], str] | None = None,
                 bounds: Mapping[str, tuple[float, float]] | None = None, tasks: Sequence[str] | None = None) -> Figure:
    """One box/violin panel per task (of ``tasks``, default all) of per-run scores ({task: {method: scores}}),
    optionally min–max normalised: by ``bounds[task]`` (a scale shared with another figure) where given, else by the
    task's own min and max."""
    rng = np.random.default_rng(0)  # fixed jitter: the same data give the same picture
    with matplotlib.rc_context(STYLE):
        fig, axes = task_grid(data.tasks if tasks is None else tasks, data.meta)
        for task, ax in axes.items():
            meta = data.meta[task]
            ax.set_title(title(meta) if title else plain(meta.label))
            task_scores = scores.get(task, {})
            if not task_scores:
                _empty(ax)
                continue
            if normalise:
                task_scores = min_max_normalize(task_scores, (bounds or {}).get(task))
                ax.set_ylim(-0.08, 1.08)
            plot_scores(ax, task_scores, data.methods, kind=kind, rng=rng)
        row_label(fig, ylabel)
        add_legend(fig, data.methods)
    return fig


SWITCH_TITLES = {"error": "switch on |e| > ε (text, Fig. 1)", "delta": "switch on Δ(s) > ε (typeset eq. 12)"}


def delta_loss_figure(curves: Mapping[str, object]) -> Figure:
    """Fig. 1: the Δ loss of eq. (12) against the constraint error e = ln π + H* + Δ, one panel per switch reading.

    ``curves`` maps a switch reading ('error', 'delta') to an object with arrays ``error`` and ``loss`` and the
    scalars ``epsilon``, ``alpha``, ``log_pi`` and ``act_dim`` (``slackrl.algo.temperature.delta_loss_curves``
    computes them with the learner's own loss). Dashed: e = ±ε; the dot marks the loss's lowest point.
    """
    with matplotlib.rc_context(STYLE):
        fig = new_figure((max(PANEL_SIZE[0] * len(curves), MIN_WIDTH) + 0.6, PANEL_SIZE[1] + 0.7))
        axes = np.atleast_1d(fig.subplots(1, len(curves), squeeze=False, sharey=True)).ravel()
        for ax, (switch, curve) in zip(axes, curves.items()):
            error, loss = np.asarray(curve.error), np.asarray(curve.loss)  # type: ignore[attr-defined]
            eps = float(curve.epsilon)  # type: ignore[attr-defined]
            ax.plot(error, loss, color=method_color("slack"))
            for x in (-eps, eps):
                ax.axvline(x, color=REFERENCE_COLOR, linestyle="--", linewidth=1.0)
            low = int(np.argmin(loss))
            ax.plot(error[low], loss[low], "o", color=method_color("slack"), markersize=4)
            ax.set_title(SWITCH_TITLES.get(switch, switch))
            ax.set_xlabel("e = ln π + H* + Δ")
        axes[0].set_ylabel("Δ loss")
        first = next(iter(curves.values()))
        fig.suptitle(f"|A| = {first.act_dim}, H* = −|A|, ln π = {first.log_pi:g}, α = {first.alpha:g},"  # type: ignore[attr-defined]
                     f" ε = {first.epsilon:g}", fontsize=9)  # type: ignore[attr-defined]
    return fig


def plot_probability_of_improvement(ax: Axes, poi: Mapping[str, Interval], colors: Mapping[str, str]) -> Axes:
    """P(X > Y) with CIs as horizontal bars, one row per label, and the no-difference line at 0.5."""
    names = list(poi)
    for i, name in enumerate(names):
        iv = poi[name]
        if not math.isfinite(iv.point):
            continue
        color = colors.get(name, REFERENCE_COLOR)
        if math.isfinite(iv.low) and math.isfinite(iv.high):
            ax.barh(i, iv.high - iv.low, left=iv.low, height=0.5, color=color, alpha=0.35)
        ax.vlines(iv.point, i - 0.3, i + 0.3, color=color, linewidth=2)
        ax.plot(iv.point, i, "o", color=color, markersize=4)
    ax.axvline(0.5, color=REFERENCE_COLOR, linestyle="--", linewidth=1.0)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels([plain(name) for name in names])
    ax.set_ylim(-0.6, len(names) - 0.4)
    ax.invert_yaxis()
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel("Probability of improvement")
    ax.grid(axis="y", visible=False)
    return ax


@dataclass(frozen=True)
class PairAggregate:
    """The aggregate statistics of one pair of methods over the tasks both have."""

    methods: tuple[str, ...]
    """(method, baseline), or one method when there is nothing to compare."""
    tasks: str
    """The labels of those tasks, comma-separated."""
    n_tasks: int
    iqm: Mapping[str, Mapping[str, Interval]]
    """{panel name: {method: IQM interval}}."""
    poi: Mapping[str, Interval]
    """{panel name: P(method > baseline) interval}."""


def _scale_limits(ax: Axes, intervals: Iterable[Interval], unit: bool) -> None:
    """x limits that show [0, 1] (``unit``) or 0, and every interval; three plain ticks."""
    values = [v for iv in intervals for v in (iv.point, iv.low, iv.high) if math.isfinite(v)]
    low, high = (0.0, 1.0) if unit else (0.0, 0.0)
    low, high = min([low, *values]), max([high, *values])
    pad = 0.06 * max(high - low, 0.5)
    ax.set_xlim(low - pad, high + pad)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=3))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))


def aggregate_figure(pairs: Sequence[PairAggregate], differences: Iterable[str] = ()) -> Figure:
    """Extra: per pair of methods (a row), the IQM of each on every metric (one panel per metric, on the aggregate
    scale of :mod:`slackrl.report.scale`) and P(method > baseline) per metric (the last panel), each with its
    95% CI. ``differences``: panel names of differences of scores (shown around 0, not on [0, 1])."""
    from slackrl.report import scale

    differences = set(differences)
    panels = list(dict.fromkeys(name for pair in pairs for name in pair.iqm))
    with_poi = any(pair.poi for pair in pairs)
    rows = max((max(len(pair.methods), len(pair.poi)) for pair in pairs), default=1)
    with matplotlib.rc_context(STYLE):
        fig = new_figure((2.0 * len(panels) + 2.6 * with_poi + 1.4, (0.38 * rows + 1.0) * len(pairs) + 0.5))
        grid = fig.subplots(len(pairs), len(panels) + with_poi, squeeze=False,
                            width_ratios=[1] * len(panels) + [1.3] * with_poi)
        for r, pair in enumerate(pairs):
            title = " vs ".join(method_label(m) for m in pair.methods)
            for c, name in enumerate(panels):
                ax = grid[r, c]
                intervals = pair.iqm.get(name, {})
                plot_intervals(ax, intervals, pair.methods)
                _scale_limits(ax, intervals.values(), unit=name not in differences)
                if not intervals:
                    ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", fontsize=8,
                            color=REFERENCE_COLOR)
                ax.set_title(f"IQM: {plain(name)}" if r == 0 else "")
                if c:
                    ax.set_yticklabels([])
                else:
                    ax.set_ylabel(f"{textwrap.fill(title, 24)}\n{pair.n_tasks} task{'s' if pair.n_tasks != 1 else ''}",
                                  fontsize=8)
                if r == len(pairs) - 1:
                    ax.set_xlabel(textwrap.fill(scale.DIFFERENCE_LABEL if name in differences else scale.LABEL, 22))
            if with_poi:
                ax = grid[r, -1]
                if pair.poi:
                    colors = {k: method_color(pair.methods[0]) for k in pair.poi}
                    plot_probability_of_improvement(ax, dict(pair.poi), colors)
                    ax.set_title(plain(f"P({method_label(pair.methods[0])} > {method_label(pair.methods[1])})"))
                    ax.xaxis.set_major_locator(MaxNLocator(nbins=3))
                    if r != len(pairs) - 1:
                        ax.set_xlabel("")
                else:
                    ax.set_visible(False)
    return fig


AXIS_STYLES = {"x": "-", "y": "--", "z": ":"}
SIGNAL_LABELS = {"tracking_error": "Tracking error [m]", "k_p": "$k_p$ [N/m]", "k_d": "$k_d$ [N s/m]"}
"""Labels of the variable-impedance task's signals, in the order of the figure's rows (other signals follow)."""
SIGNAL_LINES = {"tracking_error": 0.05}
"""Dashed reference lines: the tracking-error threshold of eq. 14."""


def signal_groups(names: Iterable[str]) -> dict[str, list[str]]:
    """Signals by panel: names ending in _x, _y, _z share one (their prefix), any other has its own."""
    groups: dict[str, list[str]] = {}
    for name in names:
        prefix, _, axis = name.rpartition("_")
        groups.setdefault(prefix if prefix and axis in AXIS_STYLES else name, []).append(name)
    known = list(SIGNAL_LABELS)
    order = sorted(groups, key=lambda g: (known.index(g) if g in known else len(known), g))
    return {g: groups[g] for g in order}


def trace_figure(episodes: Mapping[str, pd.DataFrame], caption_kind: str = "") -> Figure:
    """One test episode per method (columns): its per-step signals (rows; e.g. tracking error, k_p and k_d, one
    line per axis). ``episodes``: {method: rows of ``results.traces()`` for one episode}."""
    methods = list(episodes)
    names = list(dict.fromkeys(n for rows in episodes.values() for n in rows["name"]))
    groups = signal_groups(names)
    with matplotlib.rc_context(STYLE):
        fig = new_figure((max(2.6 * len(methods), MIN_WIDTH), 1.6 * len(groups) + 0.5))
        grid = fig.subplots(len(groups), len(methods), squeeze=False, sharex=True, sharey="row")
        for c, method in enumerate(methods):
            rows = episodes[method]
            seed = int(rows["seed"].iloc[0])
            grid[0, c].set_title(f"{method_label(method)} (seed {seed}{', ' + caption_kind if caption_kind else ''})")
            for r, (group, members) in enumerate(groups.items()):
                ax = grid[r, c]
                for name in members:
                    series = rows[rows["name"] == name].sort_values("step")
                    axis = name.rpartition("_")[2] if len(members) > 1 else ""
                    ax.plot(series["step"], series["value"], color=method_color(method),
                            linestyle=AXIS_STYLES.get(axis, "-"), label=axis or None, linewidth=1.0)
                if group in SIGNAL_LINES:
                    plot_hline(ax, SIGNAL_LINES[group])
                if c == 0:
                    ax.set_ylabel(SIGNAL_LABELS.get(group, group))
                if len(members) > 1 and c == len(methods) - 1:  # beside the last panel, off its lines
                    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False, fontsize=7)
                if r == len(groups) - 1:
                    ax.set_xlabel("Control step")
    return fig


# ------------------------------------------------------------------ output
def save(fig: Figure, stem: Path, formats: Sequence[str]) -> list[Path]:
    """Write ``stem.<fmt>`` for each format; return the paths."""
    paths = []
    for fmt in formats:
        path = stem.with_suffix(f".{fmt}")
        buffer = io.BytesIO()
        fig.savefig(buffer, format=fmt, dpi=STYLE["savefig.dpi"])
        write_atomic(path, buffer.getvalue(), folder_named=True)
        paths.append(path)
    return paths


def png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    """The figure as PNG bytes (for embedding in the HTML report)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()
