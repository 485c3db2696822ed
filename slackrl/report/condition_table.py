"""Table I of the slack paper, for tasks with named test conditions: per condition and method, the mean (SD) over
seeds × test episodes of the return, the task's episode metrics, the action norm and ln π; the best method per
condition and criterion in bold. Also which traced test episode each method's figure shows.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from slackrl.conditions import BASELINE_METHOD, STANDARD_KINDS
from slackrl.files.atomic import write_atomic
from slackrl.report.data import method_order
from slackrl.report.style import method_label
from slackrl.revisions import TASK_REVISIONS


@dataclass(frozen=True)
class Criterion:
    """A column of Table I."""

    key: str
    """The column of ``results.tests()`` it summarises."""
    name: str
    unit: str
    higher_is_better: bool | None
    """Which direction is best (None: none is bolded)."""
    decimals: int | None = 2
    """Decimals shown (None: three significant digits)."""

    @property
    def header(self) -> str:
        return f"{self.name} {self.unit}".strip()


CRITERIA = (
    Criterion("episode_return", "Return", "[-]", True),
    Criterion("tracking_error", "Tracking error", "[m]", False, 3),
    Criterion("exceedance", "Threshold exceedance", "[%]", False),
    Criterion("effort", "Exerted effort", "[Nm]", False),
    Criterion("action_norm_l2", "Action norm ‖a‖₂", "[-]", False),
    Criterion("action_norm", "Action norm ‖a‖₂/√|A|", "[-]", False),
    Criterion("sampled_log_pi", "Log-likelihood of policy (sampled a)", "[-]", False),
    Criterion("log_pi", "Log-likelihood of the executed a", "[-]", False),
)
"""Table I's columns, in its order; any other episode metric a task reports follows, unbolded. The paper's action
norm (1.49–1.80 for |A| = 6) is on the scale of ‖a‖₂ with a ∈ (−1, 1)^|A|; ‖a‖₂/√|A| (at most 1) is the scale of
the other figures. The paper's log-likelihood (SAC's 6.16 ≈ |A|, where its constraint binds) is that of actions
sampled from the policy, as in training; the executed (deterministic) action's ln π, at the mode, reads higher."""
POLICY_ONLY = ("action_norm_l2", "action_norm", "sampled_log_pi", "log_pi")
"""Criteria that do not apply to a baseline without a policy (Table I's N/A)."""
TEST_COLUMNS = {"run_id", "experiment", "task", "method", "seed", "kind", "p", "amplitude", "episode",
                "episode_return", "length", "action_norm", "action_norm_l2", "log_pi", "sampled_log_pi", "entropy",
                "perturb_squash", "test_set_id", "variant"}
"""The columns of ``results.tests()`` that are not a task's episode metrics."""


def condition_tests(tests: pd.DataFrame) -> pd.DataFrame:
    """The test episodes of named conditions (every kind but deterministic and perturbed)."""
    return tests[~tests["kind"].isin(STANDARD_KINDS)] if not tests.empty else tests


def criteria_for(tests: pd.DataFrame) -> list[Criterion]:
    """Table I's criteria, then a column for every other metric present in ``tests``."""
    known = {c.key for c in CRITERIA}
    extra = sorted(c for c in tests.columns if c not in TEST_COLUMNS and c not in known
                   and pd.api.types.is_numeric_dtype(tests[c]) and tests[c].notna().any())
    present = [c for c in CRITERIA if c.key in tests.columns]
    return present + [Criterion(c, c.replace("_", " ").capitalize(), "", None, None) for c in extra]


def table(tests: pd.DataFrame, order: Sequence[str] = ()) -> pd.DataFrame:
    """Table I as a long frame: task, test, method, n, then ``<criterion>_mean`` and ``<criterion>_sd`` (sample SD
    over every test episode of every seed) and ``<criterion>_best`` (bold). Conditions in ``order`` (the names an
    experiment lists), then any other in the order first tested; the baseline first among methods; a baseline's
    action norm and ln π are NaN (N/A)."""
    frame = condition_tests(tests)
    if frame.empty:
        return pd.DataFrame()
    criteria = criteria_for(frame)
    rows = []
    for task, task_tests in frame.groupby("task", sort=False):
        tested = list(task_tests.groupby("kind")["test_set_id"].min().sort_values().index)
        kinds = [k for k in dict.fromkeys(order) if k in tested] + [k for k in tested if k not in order]
        methods = [m for m in [BASELINE_METHOD] if m in set(task_tests["method"])]
        methods += method_order(set(task_tests["method"]) - {BASELINE_METHOD})
        for kind in kinds:
            block = []
            for method in methods:
                cell = task_tests[(task_tests["kind"] == kind) & (task_tests["method"] == method)]
                if cell.empty:
                    continue
                row = {"task": task, "test": kind, "method": method, "n": len(cell), "seeds": cell["seed"].nunique()}
                for c in criteria:
                    values = cell[c.key].to_numpy(dtype=np.float64)
                    values = values[np.isfinite(values)]
                    if method == BASELINE_METHOD and c.key in POLICY_ONLY or values.size == 0:
                        row[f"{c.key}_mean"] = row[f"{c.key}_sd"] = math.nan
                    else:
                        row[f"{c.key}_mean"] = float(values.mean())
                        row[f"{c.key}_sd"] = float(values.std(ddof=1)) if values.size > 1 else math.nan
                block.append(row)
            for c in criteria:
                means = np.array([r[f"{c.key}_mean"] for r in block])
                best = _best(means, c.higher_is_better)
                for r, is_best in zip(block, best):
                    r[f"{c.key}_best"] = bool(is_best)
            rows += block
    return pd.DataFrame(rows)


def _best(means: np.ndarray, higher_is_better: bool | None) -> np.ndarray:
    """Which entries are the best finite ones (ties: all); none when fewer than two are finite or no direction."""
    finite = np.isfinite(means)
    if higher_is_better is None or finite.sum() < 2:
        return np.zeros(means.size, dtype=bool)
    target = np.nanmax(means) if higher_is_better else np.nanmin(means)
    return finite & np.isclose(means, target, rtol=1e-12, atol=0.0)


def _criteria_of(frame: pd.DataFrame) -> list[Criterion]:
    keys = [c[: -len("_mean")] for c in frame.columns if c.endswith("_mean")]
    known = {c.key: c for c in CRITERIA}
    return [known.get(k, Criterion(k, k.replace("_", " ").capitalize(), "", None, None)) for k in keys]


def _number(value: float, decimals: int | None) -> str:
    if not math.isfinite(value):
        return "N/A"
    return f"{value:.{decimals}f}" if decimals is not None else f"{value:.3g}"


def cell_text(row, c: Criterion) -> str:
    """'mean (SD)', or 'N/A'."""
    mean, sd = row[f"{c.key}_mean"], row[f"{c.key}_sd"]
    if not math.isfinite(mean):
        return "N/A"
    return f"{_number(mean, c.decimals)} ({_number(sd, c.decimals) if math.isfinite(sd) else '—'})"


def display_rows(frame: pd.DataFrame) -> tuple[list[str], list[tuple[list[str], list[bool]]]]:
    """Header and rows (cells, bold flags) for people: test and task labels, method labels, 'mean (SD)' cells."""
    criteria = _criteria_of(frame)
    several_tasks = frame["task"].nunique() > 1
    header = (["Task"] if several_tasks else []) + ["Test", "Method", "n"] + [c.header for c in criteria]
    rows = []
    for _, r in frame.iterrows():
        lead = ([str(r["task"])] if several_tasks else []) + [str(r["test"]).capitalize(), method_label(r["method"]),
                                                               str(int(r["n"]))]
        cells = lead + [cell_text(r, c) for c in criteria]
        bold = [False] * len(lead) + [bool(r[f"{c.key}_best"]) for c in criteria]
        rows.append((cells, bold))
    return header, rows


def markdown(frame: pd.DataFrame) -> str:
    """Table I in GitHub Markdown, the best in bold."""
    header, rows = display_rows(frame)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for cells, bold in rows:
        lines.append("| " + " | ".join(f"**{c}**" if b else c for c, b in zip(cells, bold)) + " |")
    return "\n".join(lines) + "\n"


def html_table(frame: pd.DataFrame) -> str:
    """Table I as an HTML table, the best in bold."""
    header, rows = display_rows(frame)
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = []
    for cells, bold in rows:
        tds = []
        for i, (c, b) in enumerate(zip(cells, bold)):
            text = f"<strong>{html.escape(c)}</strong>" if b else html.escape(c)
            tds.append(f'<td class="text">{text}</td>' if i < 2 else f"<td>{text}</td>")
        body.append("<tr>" + "".join(tds) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


NOTE = ("Per test condition and method: mean (SD) over every test episode of every seed (seeds × trajectories, "
        "as in the paper's Table I); the best per condition and criterion in bold (highest return, lowest "
        "otherwise). Fixed: the initial impedance held, no policy, so action norm and ln π do not apply (N/A). "
        "ln π: the mean log-likelihood of the policy's own (deterministic) actions.")


def revision_note(runs: pd.DataFrame, current: Mapping[str, int] = TASK_REVISIONS) -> str:
    """One sentence per task whose runs trained at a revision older than the task's ``current`` one ('' if none):
    their numbers are of the task as it was."""
    notes = []
    for task, task_runs in runs.groupby("task", sort=False):
        now = int(current.get(task, 0))
        trained = sorted({int((c or {}).get("task_revision", 0)) for c in task_runs["config"]})
        older = [r for r in trained if r < now]
        if older:
            notes.append(f"{task}: runs of task revision {', '.join(map(str, older))}, older than its current"
                         f" revision {now}; their numbers are of the task as it was then.")
    return " ".join(notes)


def write(out: Path, frame: pd.DataFrame, experiment: str, revisions: str = "") -> list[Path]:
    """table1.csv (numbers, with the bold flags) and table1.md (with ``revisions``, :func:`revision_note`)."""
    csv = out / "table1.csv"
    write_atomic(csv, frame.to_csv(index=False).encode("utf-8"), folder_named=True)
    md = out / "table1.md"
    note = f"{NOTE} {revisions}".strip()
    write_atomic(md, f"# Table I: {experiment}\n\n{note}\n\n{markdown(frame)}".encode("utf-8"), folder_named=True)
    return [csv, md]


def listed_conditions(runs: pd.DataFrame) -> list[str]:
    """The test condition names the runs' configs list, in order (Table I's row order)."""
    names = (c for config in runs["config"] for c in (config.get("test") or {}).get("conditions", []))
    return list(dict.fromkeys(names))


def traced_episodes(traces: pd.DataFrame, frame: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Per method (Table I's order), the traced episode its figure shows: the first condition's episode 0 of the
    lowest seed that has one; {method: its rows of ``traces``}."""
    if traces.empty or frame.empty:
        return {}
    first_kind = frame["test"].iloc[0]
    chosen = traces[(traces["kind"] == first_kind) & (traces["episode"] == 0)]
    out = {}
    for method in dict.fromkeys(frame["method"]):
        rows = chosen[chosen["method"] == method]
        if rows.empty:
            continue
        seed = rows["seed"].min()
        rows = rows[rows["seed"] == seed]
        out[method] = rows[rows["test_set_id"] == rows["test_set_id"].max()]
    return out
