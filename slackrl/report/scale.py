"""The aggregate statistics' score scale: per task, 0 is an untrained agent and 1 the best run.

- 0: the median return of the first training episode of the task's runs (random warm-up actions, or a policy
  not yet trained); where the task has no training episode (imported runs only), the lowest score instead.
- 1: the best per-run score of the task: the highest of its runs' deterministic and perturbed test scores and
  final training returns.

So a tie of two methods that both learned stays a tie (−126.5 against −127.5 is 0.999 against 0.998 when the
untrained agent scores −1200), where a min–max scale over the methods' own scores would stretch it to 1 against 0.
Figs. 4 and 6 keep their own scale (min–max over the task's test scores of both kinds): another label.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pandas as pd

LABEL = "Score (0 = untrained, 1 = best run)"
"""The axis label of every figure on this scale."""
DIFFERENCE_LABEL = "Change (units of best run − untrained)"
"""The label of a difference of scores (the perturbation drop) on this scale."""
NOTE = ("Aggregates: each task's scores on the scale 0 = untrained (median return of its runs' first training "
        "episode), 1 = best run (highest test score of any kind or final training return of its runs); the "
        "perturbation drop in units of that range.")


@dataclass(frozen=True)
class TaskRange:
    """One task's 0 and 1, and where the 0 comes from."""

    low: float
    high: float
    untrained: bool
    """Whether ``low`` is the untrained agent's return (else the lowest score, for want of episodes)."""

    def scale(self, values: np.ndarray, difference: bool = False) -> np.ndarray:
        """Scores onto [0 = untrained, 1 = best]; a ``difference`` of scores (a drop) in units of the range only.
        NaN where the range is empty (the best run no better than the untrained agent)."""
        a = np.asarray(values, dtype=np.float64)
        span = self.high - self.low
        if not span > 0:
            return np.full(a.shape, np.nan)
        return a / span if difference else (a - self.low) / span


def first_episode_returns(episodes: pd.DataFrame) -> dict[str, float]:
    """{task: median over its runs of the first recorded training episode's return}."""
    if episodes.empty:
        return {}
    first = episodes.sort_values("episode").groupby("run_id", as_index=False).first()
    return {t: float(g["episode_return"].median()) for t, g in first.groupby("task")}


def task_ranges(episodes: pd.DataFrame, scores: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]]
                ) -> dict[str, TaskRange]:
    """Per task with any score: its range. ``scores``: {metric: {task: {method: per-run scores}}} of the
    return metrics (the best of all of them is the task's 1)."""
    untrained = first_episode_returns(episodes)
    pooled: dict[str, list[np.ndarray]] = {}
    for per_task in scores.values():
        for task, per_method in per_task.items():
            pooled.setdefault(task, []).extend(np.asarray(v, dtype=np.float64) for v in per_method.values())
    out = {}
    for task, arrays in pooled.items():
        values = np.concatenate(arrays)
        values = values[np.isfinite(values)]
        if not values.size:
            continue
        low = untrained.get(task)
        out[task] = TaskRange(float(values.min()) if low is None else low, float(values.max()), low is not None)
    return out
