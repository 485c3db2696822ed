"""What the report shows, read from the store: runs, curves and test scores of one experiment, plus notes on
whatever is missing. Everything here is read-only and tolerant of partial data."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import pandas as pd

from slackrl.conditions import BASELINE_METHOD
from slackrl.config import METHODS, TASK_ALIASES, TRAIN_FIELDS, default_target_entropy
from slackrl.errors import ConfigError, SlackrlError, did_you_mean
from slackrl.report.protocols import Protocol, choose_protocols
from slackrl.store import results
from slackrl.store.selection import IMPORTED, Selection, choose
from slackrl.store.source import Database

SIMULATORS = ("MuJoCo", "PyBullet", "MinAtar", "Other")
"""Row order of the per-task figures (the paper: MuJoCo on top, PyBullet below)."""

MUJOCO_NAMES = ("Hopper", "HalfCheetah", "Ant", "Walker2d", "Humanoid", "HumanoidStandup", "Swimmer", "Reacher",
                "Pusher", "InvertedPendulum", "InvertedDoublePendulum")

SHORT_NAMES = {gym_id: alias for alias, gym_id in TASK_ALIASES.items()}
TEST_KINDS = ("deterministic", "perturbed")


@dataclass(frozen=True)
class TaskMeta:
    """How a task is labelled and which reference line its ln π panel gets."""

    task: str
    label: str
    simulator: str
    act_dim: int | None
    log_pi_lines: tuple[float, ...]
    """Values of ln π = −H* (one per distinct H* among the task's runs); empty when H* is unknown."""
    discrete: bool = False
    """Whether the task's actions are discrete (|A| is then the number of actions)."""


@dataclass
class ReportData:
    """One experiment's chosen runs, episodes and test sets, with missing-data notes."""

    experiment: str
    description: str
    config: dict[str, Any]
    runs: pd.DataFrame
    episodes: pd.DataFrame
    tests: pd.DataFrame
    tasks: list[str]
    methods: list[str]
    """The trained methods (a baseline such as 'fixed' appears only in the tests and Table I)."""
    meta: dict[str, TaskMeta]
    missing: list[str] = field(default_factory=list)
    config_hash: str | None = None
    """The experiment config shown (None: all of them)."""
    config_label: str = ""
    """How that config was chosen, for people."""
    superseded: str | None = None
    """One line on the runs of other configs left out, or None."""
    run_config: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["run_id", "config"]))
    """run_id → the config each shown run belongs to (the Runs table's first column)."""
    traces: pd.DataFrame = field(default_factory=pd.DataFrame)
    """Per-step signals of traced test episodes (tasks with test conditions)."""
    protocols: list[Protocol] = field(default_factory=list)
    """The test protocol shown per task and kind (see :mod:`slackrl.report.protocols`)."""
    left_out_tests: list[str] = field(default_factory=list)
    """One line per group of test sets of another protocol, left out."""


def simulator_of(task: str, task_runs: pd.DataFrame | None = None) -> str:
    """The simulator recorded with the task's runs; for runs recorded without it, guessed from the task's name."""
    recorded = _recorded(task_runs, "simulator")
    if recorded is not None:
        return str(recorded)
    if "Bullet" in task:
        return "PyBullet"
    return "MuJoCo" if task.split("-")[0] in MUJOCO_NAMES else "Other"


def act_dim_of(task_runs: pd.DataFrame) -> int | None:
    """|A| as recorded with the task's runs at registration; None for runs recorded without it."""
    recorded = _recorded(task_runs, "act_dim")
    return None if recorded is None else int(recorded)


def is_discrete(task_runs: pd.DataFrame) -> bool:
    """Whether the task's runs recorded discrete actions (runs recorded before slackrl knew them are all Box)."""
    return _recorded(task_runs, "action_space") == "discrete"


def _recorded(task_runs: pd.DataFrame | None, column: str):
    if task_runs is None or column not in task_runs:
        return None
    values = task_runs[column].dropna()
    return values.iloc[0] if len(values) else None


def method_order(methods) -> list[str]:
    """Known methods in their canonical order (sac, slack), then any others alphabetically."""
    present = set(methods)
    return [m for m in METHODS if m in present] + sorted(present - set(METHODS))


def with_variant_in_method(frame: pd.DataFrame) -> pd.DataFrame:
    """For experiments with variants (ablations), plot each (method, variant) as its own 'method'."""
    if "variant" not in frame or not (frame["variant"] != "").any():
        return frame
    frame = frame.copy()
    tagged = frame["variant"] != ""
    frame.loc[tagged, "method"] = frame.loc[tagged, "method"] + ":" + frame.loc[tagged, "variant"]
    return frame


def resolve_experiment(db: Database, experiment: str | None) -> str:
    """The experiment to report: the named one, or the only one in the database."""
    names = list(results.experiments(db)["name"])
    if not names:
        raise SlackrlError("the database has no experiments yet: run `slackrl train` first")
    if experiment is None:
        if len(names) == 1:
            return names[0]
        raise ConfigError(f"the database has {len(names)} experiments; pick one with --experiment: {', '.join(names)}")
    if experiment not in names:
        raise ConfigError(f"unknown experiment '{experiment}'{did_you_mean(experiment, names)}; known: {', '.join(names)}")
    return experiment


def _seeds(values) -> str:
    values = sorted(int(v) for v in values)
    return ("seed " if len(values) == 1 else "seeds ") + ", ".join(map(str, values))


def _one_line(text: Any, limit: int = 120) -> str:
    line = str(text or "").strip().splitlines()[0] if str(text or "").strip() else "no error message"
    return line if len(line) <= limit else line[: limit - 1] + "…"


def load(db: Database, experiment: str | None,
         selection: Selection | None = None, test_episodes: int | None = None) -> ReportData:
    """Read one experiment's chosen runs (see :mod:`slackrl.report.selection`; by default its config most
    recently trained) and one test protocol per task and kind (``test_episodes`` episodes, default the
    experiment's configured count); SlackrlError when it is unknown or has no results."""
    name = resolve_experiment(db, experiment)
    exp_row = results.experiments(db).set_index("name").loc[name]
    all_runs = results.runs(db, name)
    chosen = choose(db, name, all_runs, selection or Selection(), exp_row["config"])
    runs = all_runs[all_runs["run_id"].isin(chosen.run_ids)].reset_index(drop=True)
    if runs.empty:
        if not all_runs.empty:
            raise SlackrlError(f"experiment '{name}' has no runs of {chosen.label}"
                               f"{' (config ' + chosen.config_hash + ')' if chosen.config_hash else ''}: train it"
                               f" (`slackrl train --experiment {name}`), or pick a stored config with --config-hash"
                               " or --all-configs (`slackrl experiments` lists them)")
        raise SlackrlError(f"experiment '{name}' has no runs: run `slackrl train --experiment {name}` first")
    episodes = results.episodes(db, name)
    tests = results.tests(db, name)
    data = assemble(name, str(exp_row["description"] or ""), chosen.config, runs,
                    episodes[episodes["run_id"].isin(chosen.run_ids)], tests[tests["run_id"].isin(chosen.run_ids)],
                    results.traces(db, name), test_episodes)
    data.config_hash, data.config_label = chosen.config_hash, chosen.label
    data.superseded, data.run_config = chosen.superseded, chosen.run_config
    return data


def assemble(name: str, description: str, config: dict[str, Any], runs: pd.DataFrame, episodes: pd.DataFrame,
             tests: pd.DataFrame, traces: pd.DataFrame | None = None, test_episodes: int | None = None) -> ReportData:
    """The report's data from the read API's frames of the chosen runs (from the store, or from an export of them:
    :func:`slackrl.export.read_tables`); ``config`` is the experiment's definition; one test protocol per task and
    kind (``test_episodes`` episodes, default the experiment's count). SlackrlError when there is nothing to report."""
    runs, episodes, tests = (with_variant_in_method(f.reset_index(drop=True)) for f in (runs, episodes, tests))
    tests = with_l2_action_norm(tests, runs)
    configured = config.get("test_episodes")
    chosen_tests = choose_protocols(tests, configured if isinstance(configured, int) else None, test_episodes,
                                    {t: SHORT_NAMES.get(t, t) for t in set(runs["task"])})
    tests = chosen_tests.tests
    traces = pd.DataFrame(columns=["test_set_id"]) if traces is None else traces
    traces = with_variant_in_method(traces[traces["test_set_id"].isin(set(tests["test_set_id"]))])
    if episodes.empty and tests.empty:
        counts = runs["status"].value_counts().to_dict()
        summary = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        raise SlackrlError(f"experiment '{name}' has no results yet ({len(runs)} run{'s' if len(runs) != 1 else ''}:"
                           f" {summary}): nothing to report (run `slackrl train --experiment {name}`)")

    tasks = [t for t in config.get("tasks", []) if t in set(runs["task"])]
    tasks += sorted(set(runs["task"]) - set(tasks))
    planned = set() if config.get("variants") else set(config.get("methods", []))  # variants: labels come from runs
    methods = method_order((set(runs["method"]) - {BASELINE_METHOD}) | planned)
    meta = {t: _task_meta(t, runs[runs["task"] == t]) for t in tasks}
    data = ReportData(name, description, config, runs, episodes, tests, tasks, methods, meta, traces=traces,
                      protocols=chosen_tests.protocols, left_out_tests=chosen_tests.left_out)
    data.missing = missing_notes(data)
    return data


def with_l2_action_norm(tests: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """``tests`` with ``action_norm_l2`` = ‖a‖₂ = action_norm · √|A| for Box actions (NaN for discrete ones and where
    |A| was not recorded): the paper's Table I scale beside the normalised one."""
    if tests.empty or "act_dim" not in runs or "action_norm" not in tests:
        return tests.assign(action_norm_l2=np.nan)
    box = runs[runs.get("action_space", pd.Series("box", index=runs.index)).fillna("box") != "discrete"]
    dims = box.set_index("run_id")["act_dim"].astype(float)
    return tests.assign(action_norm_l2=tests["action_norm"] * np.sqrt(tests["run_id"].map(dims)))


def _task_meta(task: str, task_runs: pd.DataFrame) -> TaskMeta:
    act_dim = act_dim_of(task_runs)
    discrete = is_discrete(task_runs)
    lines: set[float] = set()
    for cfg in task_runs["config"]:
        train = cfg.get("train") or {}
        target = train.get("target_entropy")
        if target is not None:
            lines.add(-float(target))
        elif act_dim is not None:  # the default H*: −|A|, or a fraction of ln |A| for discrete actions
            fraction = train.get("target_entropy_fraction", TRAIN_FIELDS["target_entropy_fraction"].default)
            lines.add(-default_target_entropy(act_dim, discrete, fraction))
    return TaskMeta(task, SHORT_NAMES.get(task, task), simulator_of(task, task_runs), act_dim, tuple(sorted(lines)),
                    discrete)


def labels_of(data: ReportData) -> dict[str, str]:
    """Task id → the label figures and tables use."""
    return {t: m.label for t, m in data.meta.items()}


def tasks_of_kind(data: ReportData, discrete: bool) -> list[str]:
    """The experiment's tasks with discrete actions (``discrete``) or with Box actions."""
    return [t for t in data.tasks if data.meta[t].discrete == discrete]


def missing_notes(data: ReportData) -> list[str]:
    """Plain-language notes on every expected run or result that is absent, grouped by task and method."""
    notes: list[str] = []
    cfg = data.config
    expected_seeds = [int(s) for s in cfg.get("seeds", [])]
    runs = data.runs
    n_episodes = data.episodes.groupby("run_id")["episode"].max().add(1) if not data.episodes.empty else pd.Series(dtype=int)
    last_step = data.episodes.groupby("run_id")["env_step"].max() if not data.episodes.empty else pd.Series(dtype=int)
    kinds = data.tests.groupby("run_id")["kind"].agg(set) if not data.tests.empty else pd.Series(dtype=object)

    for method in cfg.get("methods", []):
        if method not in set(runs["method"]):
            notes.append(f"method {method}: no runs registered")
    for task in cfg.get("tasks", []):
        if task not in set(runs["task"]):
            notes.append(f"{task}: no runs registered")
    for task in data.tasks:
        label = data.meta[task].label
        t_runs = runs[(runs["task"] == task) & (runs["method"] != BASELINE_METHOD)]  # a baseline trains nothing
        present = method_order(t_runs["method"])
        if data.meta[task].act_dim is None:
            notes.append(f"{label}: |A| not recorded with its runs (a rerun of `slackrl train` records it): no |A| in titles"
                         + ("" if data.meta[task].log_pi_lines else ", no ln π = −H* line"))
        if len(present) < 2 and len(data.methods) >= 2:
            notes.append(f"{label}: only {', '.join(present)} has runs: no method comparison")
        for method in present:
            m_runs = t_runs[t_runs["method"] == method]
            where = f"{label} / {method}"
            imported = "origin" in m_runs and bool((m_runs["origin"] == IMPORTED).all())  # trained elsewhere
            absent = sorted(set(expected_seeds) - set(m_runs["seed"]))
            if absent and not imported:
                notes.append(f"{where}: {_seeds(absent)} not registered")
            for status, group in m_runs.groupby("status"):
                seeds = _seeds(group["seed"])
                if status == "pending":
                    notes.append(f"{where}: {seeds} not started (pending)")
                elif status in ("running", "interrupted"):
                    progress = []
                    for _, row in group.iterrows():
                        budget = row["config"].get("budget", {})
                        done = last_step.get(row["run_id"], 0) if budget.get("unit") == "steps" else n_episodes.get(row["run_id"], 0)
                        progress.append(f"{int(done)}/{budget.get('amount', '?')} {budget.get('unit', 'episodes')}")
                    word = "still training" if status == "running" else "interrupted"
                    notes.append(f"{where}: {seeds} {word} ({'; '.join(progress)}): partial curves")
                elif status == "failed":
                    errors = sorted({_one_line(e) for e in group["error"]})
                    notes.append(f"{where}: {seeds} failed ({' | '.join(errors)}): curves up to the failure")
            finished = m_runs[m_runs["status"] == "finished"]
            lacking: dict[tuple[str, ...], list[int]] = {}
            for run_id, seed in zip(finished["run_id"], finished["seed"]):
                absent_kinds = tuple(k for k in TEST_KINDS if k not in kinds.get(run_id, set()))
                if absent_kinds:
                    lacking.setdefault(absent_kinds, []).append(seed)
            for absent_kinds, lacking_seeds in lacking.items():
                what = "any test" if len(absent_kinds) > 1 else f"a {absent_kinds[0]} test"
                notes.append(f"{where}: {_seeds(lacking_seeds)} finished without {what} (run `slackrl eval`)")
            started = m_runs[m_runs["status"] != "pending"]
            no_curve = [s for r, s in zip(started["run_id"], started["seed"]) if r not in n_episodes.index]
            if no_curve and not imported:
                notes.append(f"{where}: {_seeds(no_curve)} recorded no training episode")
    return notes


# ------------------------------------------------------------------ curves
def smooth_series(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` points (fewer at the start), ignoring NaN."""
    values = np.asarray(values, dtype=np.float64)
    if window <= 1 or values.size == 0:
        return values
    return pd.Series(values).rolling(window, min_periods=1).mean().to_numpy()


def curves(episodes: pd.DataFrame, task: str, column: str, x: str = "episodes", smooth: int = 1,
           points: int = 200) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One task's ``column`` per run on a common x grid: (grid, {method: (runs, len(grid)) with NaN}).

    ``x='episodes'``: the grid is episode 1..N and each run fills its own episodes. ``x='steps'``: each run is
    interpolated at ``points`` env steps spanning all runs, NaN outside the steps it reached.
    """
    frame = episodes[episodes["task"] == task]
    if frame.empty:
        return np.empty(0), {}
    series = {}
    for (method, run_id), group in frame.groupby(["method", "run_id"], sort=False):
        group = group.sort_values("episode")
        values = smooth_series(group[column].to_numpy(dtype=np.float64), smooth)
        key = group["episode"].to_numpy() + 1 if x == "episodes" else group["env_step"].to_numpy(dtype=np.float64)
        series.setdefault(method, []).append((key, values))
    if x == "episodes":
        grid = np.arange(1, int(frame["episode"].max()) + 2, dtype=np.float64)
    else:
        grid = np.linspace(float(frame["env_step"].min()), float(frame["env_step"].max()), points)
    out = {}
    for method in method_order(series):
        rows = np.full((len(series[method]), grid.size), np.nan)
        for i, (key, values) in enumerate(series[method]):
            if x == "episodes":
                rows[i, key.astype(int) - 1] = values
            else:
                ok = np.isfinite(values)
                if ok.sum() >= 1:
                    inside = (grid >= key[ok].min()) & (grid <= key[ok].max())
                    rows[i, inside] = np.interp(grid[inside], key[ok], values[ok])
        out[method] = rows
    return grid, out


# ------------------------------------------------------------------ test scores
def run_test_scores(tests: pd.DataFrame, kind: str, column: str = "episode_return") -> pd.DataFrame:
    """One score per run and test kind: the median over its test episodes (the paper's per-run test score).

    Columns: run_id, task, method, seed, score, p, amplitude, episodes.
    """
    frame = tests[tests["kind"] == kind]
    if frame.empty:
        return pd.DataFrame(columns=["run_id", "task", "method", "seed", "score", "p", "amplitude", "episodes"])
    grouped = frame.groupby(["run_id", "task", "method", "seed"], as_index=False).agg(
        score=(column, "median"), p=("p", "first"), amplitude=("amplitude", "first"), episodes=(column, "size"))
    return grouped


def perturbation_drops(tests: pd.DataFrame) -> pd.DataFrame:
    """Per run with both kinds of test: its perturbed score minus its deterministic score (medians of its test
    episodes' returns); negative when the perturbation costs return. Columns as :func:`run_test_scores`'s."""
    det = run_test_scores(tests, "deterministic")
    pert = run_test_scores(tests, "perturbed")
    both = pert.merge(det[["run_id", "score"]], on="run_id", suffixes=("", "_deterministic"))
    both["score"] = both["score"] - both.pop("score_deterministic")
    return both


def finite_mean(values: np.ndarray) -> float:
    """The mean of the finite values (NaN when there are none)."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else math.nan


def final_episode_values(data: ReportData, column: str = "episode_return", fraction: float = 0.1,
                         statistic: Callable[[np.ndarray], float] = finite_mean) -> pd.DataFrame:
    """Per finished run: ``statistic`` of the finite values of ``column`` over the last ``fraction`` of its episodes
    (at least one episode). Columns: run_id, task, method, seed, score."""
    finished = set(data.runs.loc[data.runs["status"] == "finished", "run_id"])
    frame = data.episodes[data.episodes["run_id"].isin(finished)]
    rows = []
    for (run_id, task, method, seed), group in frame.groupby(["run_id", "task", "method", "seed"]):
        values = group.sort_values("episode")[column].to_numpy(dtype=np.float64)
        tail = values[-max(1, int(math.ceil(fraction * values.size))):]
        rows.append({"run_id": run_id, "task": task, "method": method, "seed": seed,
                     "score": statistic(tail[np.isfinite(tail)])})
    return pd.DataFrame(rows, columns=["run_id", "task", "method", "seed", "score"])


def final_train_returns(data: ReportData, fraction: float = 0.1) -> pd.DataFrame:
    """Mean training return over the last ``fraction`` of each finished run's episodes (at least one)."""
    return final_episode_values(data, "episode_return", fraction)


def by_task(scores: pd.DataFrame, tasks: list[str], methods: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """{task: {method: scores ordered by seed}} for the tasks and methods that have any score."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for task in tasks:
        t = scores[scores["task"] == task]
        per_method = {m: t[t["method"] == m].sort_values("seed")["score"].to_numpy(dtype=np.float64) for m in methods}
        per_method = {m: v for m, v in per_method.items() if v.size}
        if per_method:
            out[task] = per_method
    return out
