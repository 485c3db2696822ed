"""The slack paper's claims, each measured per task from one experiment's data and judged on one scale.

Every claim names a direction the paper states (slack lower, higher, within a band, ...) and a per-run score. On
each task the direction seen here and a test of it give one of four verdicts, the same for every claim:

- *holds*: the paper's direction, significant (p < :data:`ALPHA`);
- *direction only*: the paper's direction, not significant;
- *no sign*: the other direction, not significant;
- *contradicted*: the other direction, significant.

A claim's overall verdict is its weakest task's (the paper states each claim for every task it names): it holds
only where it holds on every task. A task whose data cannot carry the claim (every run of a method failed, so its
small spread is a floor effect) is *not scored* and says why. Everything here is a pure function of
:class:`~slackrl.report.data.ReportData`, so the claims recompute from the exported tables alone.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Sequence

import numpy as np
import pandas as pd
import scipy.stats

from slackrl.report import data as rdata
from slackrl.report import stats, tables

ALPHA = 0.05
"""Significance level of every per-task test (two-sided unless a claim says otherwise)."""


class Verdict(Enum):
    """Where one task's (or one claim's) evidence stands against the paper's direction."""

    HOLDS = "holds"
    DIRECTION_ONLY = "direction only"
    NO_SIGN = "no sign"
    CONTRADICTED = "contradicted"
    NOT_SCORED = "not scored"
    NO_DATA = "no data"


SCALE = (Verdict.HOLDS, Verdict.DIRECTION_ONLY, Verdict.NO_SIGN, Verdict.CONTRADICTED)
"""The scored verdicts, from the paper's side to the other."""


def judge(direction: bool | None, p: float) -> Verdict:
    """The verdict of one task: the paper's direction or not, significant (p < ALPHA) or not."""
    if direction is None:
        return Verdict.NO_DATA
    significant = math.isfinite(p) and p < ALPHA
    if direction:
        return Verdict.HOLDS if significant else Verdict.DIRECTION_ONLY
    return Verdict.CONTRADICTED if significant else Verdict.NO_SIGN


@dataclass(frozen=True)
class TaskResult:
    """One task's measurement of one claim."""

    task: str
    text: str
    verdict: Verdict
    p: float = math.nan


@dataclass
class Claim:
    """One of the paper's claims, measured on every task it concerns."""

    key: str
    claim: str
    """What the paper says, briefly."""
    rows: list[TaskResult] = field(default_factory=list)
    note: str = ""
    """How it is measured."""

    @property
    def verdict(self) -> Verdict:
        """The weakest scored task verdict; 'not scored' or 'no data' when no task is scored."""
        scored = [r.verdict for r in self.rows if r.verdict in SCALE]
        if scored:
            return max(scored, key=SCALE.index)
        return Verdict.NOT_SCORED if any(r.verdict is Verdict.NOT_SCORED for r in self.rows) else Verdict.NO_DATA

    def measured(self) -> str:
        return "; ".join(f"{r.task}: {r.text} — *{r.verdict.value}*" for r in self.rows) or "—"


# ------------------------------------------------------------------ per-run scores and tests
def by_method(frame: pd.DataFrame, task: str) -> dict[str, np.ndarray]:
    """{'sac', 'slack'}: the finite per-run scores of one task."""
    t = frame[frame["task"] == task]
    return {m: stats.finite(t.loc[t["method"] == m, "score"]) for m in ("sac", "slack")}


def fmt(x: float, digits: int = 3) -> str:
    return tables.fmt(float(x), digits)


def p_text(p: float, test: str = "Welch p") -> str:
    return f"{test} {fmt(p, 2)}" if math.isfinite(p) else f"{test} —"


def compare(label: str, scores: dict[str, np.ndarray], slack_higher: bool, digits: int = 3) -> TaskResult:
    """slack against SAC on per-run scores: the direction of the means, Welch's two-sided p."""
    x, y = scores["slack"], scores["sac"]
    if x.size == 0 or y.size == 0:
        return TaskResult(label, "no runs of both methods", Verdict.NO_DATA)
    _, p = stats.welch_t_test(x, y)
    higher = float(x.mean()) > float(y.mean())
    text = (f"slack {fmt(x.mean(), digits)} vs SAC {fmt(y.mean(), digits)} (means; medians {fmt(np.median(x), digits)}"
            f" / {fmt(np.median(y), digits)}; n = {x.size}/{y.size}, {p_text(p)})")
    return TaskResult(label, text, judge(higher == slack_higher, p), p)


def within_band(x: np.ndarray, centre: float, half_width: float) -> tuple[bool, float]:
    """Whether the mean of ``x`` lies within centre ± half_width, and the p of that finding: two one-sided t tests
    (TOST) for lying inside, the stronger one-sided test for lying outside."""
    mean = float(x.mean())
    inside = abs(mean - centre) <= half_width
    if x.size < 2 or not float(x.std(ddof=1)) > 0:
        return inside, math.nan
    se, df = float(x.std(ddof=1)) / math.sqrt(x.size), x.size - 1
    above_low = scipy.stats.t.sf((mean - (centre - half_width)) / se, df)  # H0: μ ≤ centre − w
    below_high = scipy.stats.t.cdf((mean - (centre + half_width)) / se, df)  # H0: μ ≥ centre + w
    if inside:
        return True, float(max(above_low, below_high))
    return False, float(min(1.0 - above_low, 1.0 - below_high))


def minimum_gap_p(x: np.ndarray, y: np.ndarray, limit: int = 20_000) -> float:
    """Permutation p of min(x) − min(y): the share of splits of the pooled scores into groups of |x| and |y| whose
    gap is at least the observed one in the observed direction, doubled (two-sided), at most 1. Every split when
    there are at most ``limit``, else ``limit`` random ones (seeded)."""
    pooled, n = np.concatenate([x, y]), x.size
    observed = float(x.min() - y.min())
    total = math.comb(pooled.size, n)
    if total <= limit:
        splits = (np.array(c) for c in itertools.combinations(range(pooled.size), n))
    else:
        rng = np.random.default_rng(0)
        splits = (rng.choice(pooled.size, n, replace=False) for _ in range(limit))
    extreme = count = 0
    for chosen in splits:
        mask = np.zeros(pooled.size, dtype=bool)
        mask[chosen] = True
        gap = float(pooled[mask].min() - pooled[~mask].min())
        extreme += gap >= observed if observed >= 0 else gap <= observed
        count += 1
    return min(1.0, 2.0 * extreme / count)


def residual_sd(values: np.ndarray, window: int = 11) -> float:
    """The sd (ddof 1) of a series' residuals around its centred moving median (where the window is whole):
    fluctuation without the trend. NaN for fewer than ``window`` + 1 finite values."""
    values = values[np.isfinite(values)]
    if values.size <= window:
        return math.nan
    trend = pd.Series(values).rolling(window, center=True).median().to_numpy()
    residuals = (values - trend)[np.isfinite(trend)]
    return float(np.std(residuals, ddof=1))


# ------------------------------------------------------------------ the claims
def comparison_claim(key: str, text: str, data: rdata.ReportData, scores: pd.DataFrame, slack_higher: bool,
                     note: str, tasks: Sequence[str] | None = None) -> Claim:
    """A claim that slack's per-run score is higher (or lower) than SAC's on each task (default: every task)."""
    rows = [compare(data.meta[t].label, by_method(scores, t), slack_higher) for t in (tasks or data.tasks)]
    return Claim(key, text, rows, note)


def sac_log_pi_sticks_near_the_target(data: rdata.ReportData) -> Claim:
    """SAC's final ln π within ±0.1 |A| of ln π = −H* (= |A| for H* = −|A|), by an equivalence test."""
    claim = Claim("a", "SAC's mean ln π sticks to the line its temperature tuning pins it at, ln π = −H* = |A| (the "
                       "paper writes −|A|; see the corrections below)")
    final = rdata.final_episode_values(data, "log_pi", 0.1)
    for task in data.tasks:
        meta = data.meta[task]
        sac = by_method(final, task)["sac"]
        if sac.size == 0 or not meta.log_pi_lines:
            claim.rows.append(TaskResult(meta.label, "no finished SAC run (or |A| unknown)", Verdict.NO_DATA))
            continue
        line = meta.log_pi_lines[0]
        tolerance = 0.1 * (meta.act_dim or abs(line))
        inside, p = within_band(sac, line, tolerance)
        claim.rows.append(TaskResult(meta.label, f"{fmt(sac.mean())} against −H* = {fmt(line)} ± {fmt(tolerance, 2)} "
                                                 f"(mean; range {fmt(sac.min())}…{fmt(sac.max())}, n = {sac.size}, "
                                                 f"{p_text(p, 'TOST p' if inside else 't p')})",
                                     judge(inside, p), p))
    claim.note = ("A run's final ln π: the mean episodic ln π of its sampled actions over its last 10 % of episodes. "
                  "'Sticks to' is read as within 2ε = 0.1 |A| of ln π = −H*: inside that band is the paper's direction, "
                  "and its significance is the equivalence test's (two one-sided t tests); outside, the one-sided t "
                  "test of lying outside.")
    return claim


def slack_log_pi_is_lower(data: rdata.ReportData) -> Claim:
    return comparison_claim("b1", "the slack method's mean ln π is clearly lower than SAC's", data,
                            rdata.final_episode_values(data, "log_pi", 0.1), False, "Final ln π as in (a).")


def slack_log_pi_fluctuates_more(data: rdata.ReportData) -> Claim:
    return comparison_claim(
        "b2", "the slack method's ln π fluctuates more than SAC's", data,
        rdata.final_episode_values(data, "log_pi", 0.5, residual_sd), True,
        "A run's fluctuation: the sd of its episodic ln π around their centred moving median (11 episodes) over the "
        "second half of its episodes, so that a trend (ln π still drifting) does not count as fluctuation.")


def slack_action_norm_is_smaller(data: rdata.ReportData) -> Claim:
    return comparison_claim(
        "c", "the slack method's test action norm is smaller on every task", data,
        rdata.run_test_scores(data.tests, "deterministic", "action_norm"), False,
        "A run's score: the median over its deterministic test episodes of the mean ‖a‖₂/√|A|.")


def slack_test_return_better_or_comparable(data: rdata.ReportData) -> Claim:
    return comparison_claim(
        "d", "deterministic test returns: the slack method better or comparable, except on HalfCheetahM", data,
        rdata.run_test_scores(data.tests, "deterministic"), True,
        "A run's score: the median return of its deterministic test episodes. The paper's direction is slack at "
        "least SAC's; 'comparable' in the paper's words covers *no sign* too. HalfCheetahM, the paper's exception, "
        "is left out.", [t for t in data.tasks if data.meta[t].label != "HalfCheetahM"])


def slack_worst_seed_against_sac_best(data: rdata.ReportData) -> Claim:
    claim = Claim("d2", "Fig. 4's worst case: the slack method succeeds at a certain level in every trial, while SAC "
                        "sometimes fails completely (slack's worst seed above SAC's worst)")
    scores = rdata.run_test_scores(data.tests, "deterministic")
    for task in data.tasks:
        label = data.meta[task].label
        x, y = (by_method(scores, task)[m] for m in ("slack", "sac"))
        if x.size == 0 or y.size == 0:
            claim.rows.append(TaskResult(label, "no runs of both methods", Verdict.NO_DATA))
            continue
        p = minimum_gap_p(x, y)
        claim.rows.append(TaskResult(label, f"worst seed slack {fmt(x.min())} vs SAC {fmt(y.min())} (SAC's best "
                                            f"{fmt(y.max())}, slack's best {fmt(x.max())}; n = {x.size}/{y.size}, "
                                            f"{p_text(p, 'permutation p')})", judge(x.min() > y.min(), p), p))
    claim.note = ("A run's score as in (d). p: permutation test of the gap between the two methods' worst seeds over "
                  "every split of the pooled runs (two-sided); with 3 seeds per method its smallest value is 0.1, so "
                  "this claim cannot reach *holds* at that size.")
    return claim


def slack_better_on_perturbed_tests(data: rdata.ReportData) -> Claim:
    return comparison_claim("e1", "perturbed tests: the slack method outperforms SAC", data,
                            rdata.run_test_scores(data.tests, "perturbed"), True,
                            "A run's score: the median return of its perturbed test episodes.")


def slack_degrades_less_under_perturbation(data: rdata.ReportData) -> Claim:
    return comparison_claim(
        "e2", "perturbed tests: SAC suffers the larger degradation", data, rdata.perturbation_drops(data.tests), True,
        "A run's drop: its perturbed test score minus its deterministic one (medians of the test episodes' returns; "
        "below 0: the perturbation costs return); less negative is less degradation.")


FLOOR = 0.1
"""A method's runs that all score within this fraction of a task's range above its lowest score have failed."""


def slack_test_return_varies_less(data: rdata.ReportData) -> Claim:
    """Smaller variance across seeds of the deterministic test return (one-sided F tests of the variances)."""
    claim = Claim("f", "smaller variance of the test return across seeds for the slack method")
    scores = rdata.run_test_scores(data.tests, "deterministic")
    for task in data.tasks:
        label = data.meta[task].label
        x, y = (by_method(scores, task)[m] for m in ("slack", "sac"))
        if x.size < 2 or y.size < 2:
            claim.rows.append(TaskResult(label, "fewer than 2 tested seeds of a method", Verdict.NO_DATA))
            continue
        sd_x, sd_y = float(x.std(ddof=1)), float(y.std(ddof=1))
        text = f"sd slack {fmt(sd_x)} vs SAC {fmt(sd_y)} (n = {x.size}/{y.size}"
        low, high = float(min(x.min(), y.min())), float(max(x.max(), y.max()))
        floored = [m for m, v in (("slack", x), ("SAC", y)) if high > low and (v <= low + FLOOR * (high - low)).all()]
        if floored:
            claim.rows.append(TaskResult(label, text + f"): every run of {' and '.join(floored)} failed (all within "
                                                       f"{FLOOR:.0%} of the task's range above its lowest score), so "
                                                       "its small sd is a floor effect", Verdict.NOT_SCORED))
            continue
        if sd_x > 0 and sd_y > 0:
            ratio = sd_y**2 / sd_x**2
            smaller = sd_x < sd_y
            p = float(scipy.stats.f.sf(ratio, y.size - 1, x.size - 1) if smaller
                      else scipy.stats.f.sf(1.0 / ratio, x.size - 1, y.size - 1))
        else:
            smaller, p = sd_x < sd_y, math.nan
        claim.rows.append(TaskResult(label, text + f", {p_text(p, 'F-test p')})", judge(smaller, p), p))
    claim.note = ("sd over seeds of the runs' deterministic test scores; p: the one-sided F test of the variance "
                  "ratio in the direction seen. With 3 seeds per method the ratio must exceed 19 to reach p < 0.05. "
                  f"A method all of whose runs score within {FLOOR:.0%} of the task's range above its lowest score has "
                  "failed there: its spread is not scored.")
    return claim


TRAINING_DIRECTIONS = {"HopperM": True, "AntM": True, "HopperB": False, "HalfCheetahB": False}
"""Sec. IV-C on Fig. 2, per task: slack's training return higher (HopperM, AntM: "R was improved by suppressing
over-learning") or lower (HopperB, HalfCheetahB: "R tends to be worse"). HalfCheetahM and AntB change sides during
training (better early, worse later), so their final returns carry no stated direction."""


def training_returns_as_in_fig2(data: rdata.ReportData) -> Claim:
    claim = Claim("g", "Fig. 2's training returns: slack higher on HopperM and AntM, lower on HopperB and HalfCheetahB")
    final = rdata.final_episode_values(data, "episode_return", 0.1)
    for task in data.tasks:
        label = data.meta[task].label
        if label in TRAINING_DIRECTIONS:
            claim.rows.append(compare(label, by_method(final, task), TRAINING_DIRECTIONS[label]))
    claim.note = ("A run's score: its mean training return (sampled actions) over its last 10 % of episodes. Tasks "
                  "without a stated direction are left out.")
    return claim


CLAIMS: Sequence[Callable[[rdata.ReportData], Claim]] = (  # the paper's claims (a)–(g), in its order
    sac_log_pi_sticks_near_the_target,
    slack_log_pi_is_lower,
    slack_log_pi_fluctuates_more,
    slack_action_norm_is_smaller,
    slack_test_return_better_or_comparable,
    slack_worst_seed_against_sac_best,
    slack_better_on_perturbed_tests,
    slack_degrades_less_under_perturbation,
    slack_test_return_varies_less,
    training_returns_as_in_fig2,
)


def measure_claims(data: rdata.ReportData) -> list[Claim]:
    """Every claim on ``data``."""
    return [measure(data) for measure in CLAIMS]
