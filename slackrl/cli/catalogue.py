"""`slackrl tasks`: the tasks slackrl knows (the paper's aliases, its own and every task experiments.toml names), each with
its aliases, action space, |A|, simulator and what it needs installed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from rich.table import Table
from rich.text import Text

from slackrl.config import TASK_ALIASES, resolve_task_name
from slackrl.errors import SlackrlError
from slackrl.revisions import TASK_REVISIONS

NEEDS = {
    "MuJoCo": "mujoco (installed with slackrl)",
    "PyBullet": "pip install pybullet pybullet-envs-gymnasium",
    "MinAtar": "pip install 'slackrl[discrete]'",
    "Other": "",
}
"""What each simulator's tasks need beyond slackrl's own dependencies."""


@dataclass(frozen=True)
class TaskEntry:
    """One line of `slackrl tasks`."""

    task: str
    aliases: tuple[str, ...]
    action_space: str
    """'Box(3)', 'Discrete(4)', or 'not available' when the task cannot be built here."""
    act_dim: int | None
    simulator: str
    needs: str


def known_task_ids(extra: Iterable[str] = ()) -> list[str]:
    """The aliases' gymnasium ids, slackrl's own tasks and ``extra`` (ids or aliases, e.g. every task
    experiments.toml names)."""
    return sorted({*TASK_ALIASES.values(), *TASK_REVISIONS, *(resolve_task_name(t) for t in extra)})


def describe(task: str) -> TaskEntry:
    """One task's entry, built from one throwaway environment; a task whose package is missing says so."""
    from slackrl.train.envs import check_task, simulator_of, task_info

    task = resolve_task_name(task)
    aliases = tuple(a for a, target in TASK_ALIASES.items() if target == task)
    try:
        check_task(task)
        info = task_info(task)
    except (SlackrlError, ImportError, OSError) as exc:  # e.g. PyBullet or MinAtar not installed
        simulator = "PyBullet" if "Bullet" in task else "MinAtar" if task.startswith("MinAtar/") else simulator_of(task)
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return TaskEntry(task, aliases, "not available", None, simulator, NEEDS.get(simulator) or reason)
    space = f"Discrete({info.act_dim})" if info.discrete else f"Box({info.act_dim})"
    return TaskEntry(task, aliases, space, info.act_dim, info.simulator, NEEDS.get(info.simulator, ""))


def tasks_table(entries: Iterable[TaskEntry]) -> Table:
    """The entries as a rich table."""
    table = Table(title="tasks slackrl knows (any other registered gymnasium id works too)")
    for col in ("task", "aliases", "action space", "|A|", "simulator", "needs"):
        table.add_column(col, overflow="fold")
    for e in entries:
        table.add_row(*(Text(c) for c in (e.task, ", ".join(e.aliases), e.action_space,
                                          "" if e.act_dim is None else str(e.act_dim), e.simulator, e.needs)))
    return table
