"""Statistics of the report: pure functions over arrays and ``dict[method, ndarray]``, explicit random state.

Conventions (those of rliable, Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"):

- **IQM** (interquartile mean) is ``scipy.stats.trim_mean(x, 0.25)``: the mean of the values left after cutting
  ``int(0.25 n)`` from each end of the sorted sample.
- Aggregate scores are ``(runs, tasks)`` matrices; NaN marks a missing run (tasks may have different numbers of
  runs). The aggregate IQM pools every finite value, as ``rliable.metrics.aggregate_iqm`` does.
- **Stratified bootstrap**: each replicate resamples the runs of every task with replacement, task by task,
  keeping each task's number of runs; confidence intervals are percentile intervals.
- **Probability of improvement** P(X > Y) = P(x > y) + ½ P(x = y) over all pairs (the Mann–Whitney U statistic
  divided by n·m); the aggregate is its mean over the tasks where both methods have runs. Its bootstrap resamples
  X and Y independently (they are independent samples, possibly of different sizes), as rliable's
  ``StratifiedIndependentBootstrap`` does.
- Per-task tests: Welch's t-test (``scipy.stats.ttest_ind(equal_var=False)``), the two-sided Mann–Whitney U test,
  and **Cohen's d** with the pooled standard deviation as the effect size; **Holm**-adjusted p-values over the
  family of one method's comparisons with the baseline across tasks × metrics (one family per test).

The implementation needs nothing beyond NumPy and SciPy (rliable 1.2 does not import under pandas 3; the
tests check these definitions against rliable's where it imports and against ``scipy.stats.bootstrap``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Hashable, Mapping, Sequence, TypeVar

import numpy as np
import scipy.stats

K = TypeVar("K", bound=Hashable)

DEFAULT_REPS = 10_000
DEFAULT_LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """A point estimate with a confidence interval (NaN where it cannot be computed)."""

    point: float
    low: float
    high: float

    def format(self, digits: int = 3) -> str:
        """'0.512 [0.401, 0.633]' (or '—' when there is no estimate)."""
        if not math.isfinite(self.point):
            return "—"
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            return f"{self.point:.{digits}g}"
        return f"{self.point:.{digits}g} [{self.low:.{digits}g}, {self.high:.{digits}g}]"


NAN_INTERVAL = Interval(math.nan, math.nan, math.nan)


def finite(x: Sequence[float] | np.ndarray) -> np.ndarray:
    """The finite values of ``x`` as a flat float array."""
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    return a[np.isfinite(a)]


def columns(scores: np.ndarray) -> list[np.ndarray]:
    """The finite values of each task column of a ``(runs, tasks)`` matrix (a 1-D array is one task)."""
    a = np.asarray(scores, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    return [finite(a[:, j]) for j in range(a.shape[1])]


# ------------------------------------------------------------------ point estimates
def iqm(x: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean of the finite values of ``x`` (NaN when there are none)."""
    a = finite(x)
    return float(scipy.stats.trim_mean(a, 0.25)) if a.size else math.nan


def aggregate_iqm(scores: np.ndarray) -> float:
    """IQM over every finite value of a ``(runs, tasks)`` matrix (rliable's ``aggregate_iqm``)."""
    return iqm(scores)


def min_max_bounds(*scores: Mapping[str, np.ndarray]) -> tuple[float, float] | None:
    """(min, max) of every finite score of one task over all methods, seeds and the given score sets (None if none)."""
    pooled = np.concatenate([finite(v) for group in scores for v in group.values()] or [np.empty(0)])
    return (float(pooled.min()), float(pooled.max())) if pooled.size else None


def min_max_normalize(scores: Mapping[str, np.ndarray],
                      bounds: tuple[float, float] | None = None) -> dict[str, np.ndarray]:
    """Normalise one task's scores to [0, 1] by ``bounds`` (default: their own min and max over methods and seeds).

    NaN stays NaN. When the bounds are equal (no spread) every finite score maps to 0.5.
    """
    bounds = bounds if bounds is not None else min_max_bounds(scores)
    if bounds is None:
        return {m: np.asarray(v, dtype=np.float64).copy() for m, v in scores.items()}
    low, high = bounds
    out = {}
    for method, values in scores.items():
        a = np.asarray(values, dtype=np.float64)
        out[method] = np.where(np.isfinite(a), 0.5, np.nan) if high == low else (a - low) / (high - low)
    return out


def probability_of_improvement(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """P(X > Y) + ½ P(X = Y) over all pairs of the finite values of ``x`` and ``y`` (NaN if either is empty)."""
    a, b = finite(x), finite(y)
    if a.size == 0 or b.size == 0:
        return math.nan
    return float(np.mean(a[:, None] > b[None, :]) + 0.5 * np.mean(a[:, None] == b[None, :]))


def aggregate_probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """Mean over tasks of P(X_m > Y_m); ``x`` and ``y`` are ``(runs, tasks)`` with NaN for missing runs.

    Tasks where either method has no run are left out (NaN when no task has both).
    """
    values = [probability_of_improvement(a, b) for a, b in zip(columns(x), columns(y)) if a.size and b.size]
    return float(np.mean(values)) if values else math.nan


# ------------------------------------------------------------------ per-task tests
def welch_t_test(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Welch's t statistic and two-sided p of mean(x) ≠ mean(y); NaN when a group has < 2 values or no spread."""
    a, b = finite(x), finite(y)
    if a.size < 2 or b.size < 2 or (np.ptp(a) == 0 and np.ptp(b) == 0):
        return math.nan, math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = scipy.stats.ttest_ind(a, b, equal_var=False)
    return float(result.statistic), float(result.pvalue)


def mann_whitney_u(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Mann–Whitney U of ``x`` (vs ``y``) and its two-sided p (NaN when a group is empty)."""
    a, b = finite(x), finite(y)
    if a.size == 0 or b.size == 0:
        return math.nan, math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = scipy.stats.mannwhitneyu(a, b, alternative="two-sided")
    return float(result.statistic), float(result.pvalue)


def cohens_d(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """(mean x − mean y) / pooled sd, pooled sd² = ((n−1)s_x² + (m−1)s_y²)/(n+m−2); NaN if undefined."""
    a, b = finite(x), finite(y)
    if a.size < 2 or b.size < 2:
        return math.nan
    pooled = ((a.size - 1) * a.var(ddof=1) + (b.size - 1) * b.var(ddof=1)) / (a.size + b.size - 2)
    if pooled <= 0:
        return math.nan
    return float((a.mean() - b.mean()) / math.sqrt(pooled))


def compare(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> dict[str, float]:
    """All pairwise statistics of ``x`` (e.g. slack) against ``y`` (e.g. sac) on one task."""
    t, t_p = welch_t_test(x, y)
    u, u_p = mann_whitney_u(x, y)
    return {
        "n_x": int(finite(x).size),
        "n_y": int(finite(y).size),
        "welch_t": t,
        "welch_p": t_p,
        "mwu_u": u,
        "mwu_p": u_p,
        "prob_improvement": probability_of_improvement(x, y),
        "cohens_d": cohens_d(x, y),
    }


def holm(p_values: Sequence[float] | np.ndarray) -> np.ndarray:
    """Holm–Bonferroni adjusted p-values of one family of tests (NaN stays NaN and does not count).

    With the m finite p sorted ascending, p_(i) becomes max_{j ≤ i} min(1, (m − j + 1) p_(j)): rejecting where the
    adjusted p is below α controls the family-wise error rate at α."""
    p = np.asarray(p_values, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    if ok.size:
        order = ok[np.argsort(p[ok], kind="stable")]
        scaled = np.minimum(1.0, (ok.size - np.arange(ok.size)) * p[order])
        out[order] = np.maximum.accumulate(scaled)
    return out


# ------------------------------------------------------------------ bootstrap
def stratified_resample(strata: Sequence[np.ndarray], rng: np.random.Generator, reps: int) -> list[np.ndarray]:
    """For each stratum (task) of n values, a ``(reps, n)`` array resampled with replacement."""
    return [a[rng.integers(0, a.size, size=(reps, a.size))] if a.size else np.empty((reps, 0)) for a in strata]


def _percentile_interval(point: float, replicates: np.ndarray, level: float) -> Interval:
    replicates = replicates[np.isfinite(replicates)]
    if not math.isfinite(point) or replicates.size == 0:
        return Interval(point, math.nan, math.nan)
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(replicates, [tail, 100 - tail])
    return Interval(point, float(low), float(high))


def iqm_interval(scores: np.ndarray, rng: np.random.Generator, reps: int = DEFAULT_REPS,
                 level: float = DEFAULT_LEVEL) -> Interval:
    """Aggregate IQM of a ``(runs, tasks)`` matrix (or one task's 1-D array) with a stratified-bootstrap CI."""
    strata = [c for c in columns(scores) if c.size]
    point = aggregate_iqm(np.concatenate(strata)) if strata else math.nan
    if not strata:
        return NAN_INTERVAL
    if max(c.size for c in strata) < 2:  # one run per task: resampling cannot show any spread
        return Interval(point, math.nan, math.nan)
    pooled = np.concatenate(stratified_resample(strata, rng, reps), axis=1)
    return _percentile_interval(point, scipy.stats.trim_mean(pooled, 0.25, axis=1), level)


def probability_of_improvement_interval(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                                        reps: int = DEFAULT_REPS, level: float = DEFAULT_LEVEL) -> Interval:
    """Aggregate P(X > Y) with a stratified bootstrap CI (X and Y resampled independently within each task)."""
    pairs = [(a, b) for a, b in zip(columns(x), columns(y)) if a.size and b.size]
    if not pairs:
        return NAN_INTERVAL
    point = float(np.mean([probability_of_improvement(a, b) for a, b in pairs]))
    if max(max(a.size, b.size) for a, b in pairs) < 2:
        return Interval(point, math.nan, math.nan)
    xs = stratified_resample([a for a, _ in pairs], rng, reps)
    ys = stratified_resample([b for _, b in pairs], rng, reps)
    per_task = [
        np.mean(xa[:, :, None] > yb[:, None, :], axis=(1, 2)) + 0.5 * np.mean(xa[:, :, None] == yb[:, None, :], axis=(1, 2))
        for xa, yb in zip(xs, ys)
    ]
    return _percentile_interval(point, np.mean(per_task, axis=0), level)


def aggregate_intervals(scores: Mapping[str, np.ndarray], pairs: Mapping[K, tuple[str, str]],
                        rng: np.random.Generator, reps: int = DEFAULT_REPS,
                        level: float = DEFAULT_LEVEL) -> tuple[dict[str, Interval], dict[K, Interval]]:
    """Aggregate IQM per method and P(X > Y) per named pair, each with a stratified-bootstrap CI.

    ``scores`` maps a method to its ``(runs, tasks)`` matrix of (normalised) scores, all with the same task
    columns (NaN-padded where tasks have fewer runs); ``pairs`` maps a key (a label, a tuple) to (x method, y method).
    """
    iqms = {m: iqm_interval(s, rng, reps, level) for m, s in scores.items()}
    pois = {k: probability_of_improvement_interval(scores[a], scores[b], rng, reps, level) for k, (a, b) in pairs.items()}
    return iqms, pois


# ------------------------------------------------------------------ summaries
def summarize(x: Sequence[float] | np.ndarray, rng: np.random.Generator, reps: int = DEFAULT_REPS,
              level: float = DEFAULT_LEVEL) -> dict[str, float]:
    """n, median, mean, sd (ddof 1), IQM and its bootstrap CI of one method's scores on one task."""
    a = finite(x)
    ci = iqm_interval(a, rng, reps, level) if a.size else NAN_INTERVAL
    return {
        "n": int(a.size),
        "median": float(np.median(a)) if a.size else math.nan,
        "mean": float(a.mean()) if a.size else math.nan,
        "sd": float(a.std(ddof=1)) if a.size > 1 else math.nan,
        "iqm": ci.point,
        "iqm_low": ci.low,
        "iqm_high": ci.high,
    }
