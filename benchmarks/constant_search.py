#!/usr/bin/env python3
"""What a training budget buys a search that already knows the answer's form: a constant impedance.

The learning check of `benchmarks/impedance.py` asks each learner to reach, within `impedance-small`'s budget, the
Vanilla return of the best constant impedance of the scripted grid (:data:`slackrl.tasks.schedules.BEST_CONSTANT`).
This script gives that bar a yardstick. A searcher picks one constant of the same 5 × 5 grid
(:func:`slackrl.tasks.schedules.constant_grid`) by successive halving, from as many episodes as a run trains. Each
episode is a fresh trajectory, as a training episode is, and no two arms share one. Then the pick is tested on the
check's own Vanilla trajectories (seeds 0–2 × the experiment's test episodes), and the search is repeated with
other episodes. The table gives the share of the Fixed → best-constant gap the picks close, and how often a pick
reaches the bar.

Successive halving is Karnin, Koren and Somekh's (ICML 2013, "Almost optimal exploration in multi-armed bandits").
Each round spends an equal part of the budget that is left over the arms still in, at least one episode each,
and keeps the better half by mean return. The budget's last round gives the two finalists what remains.

    python benchmarks/constant_search.py                       # 60 and 120 episodes, 20 searches each
    python benchmarks/constant_search.py --episodes 60 --searches 5
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import Counter
from pathlib import Path
from typing import Callable, Hashable, Sequence, TypeVar

import numpy as np
from impedance import share_of_gap

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

Arm = TypeVar("Arm", bound=Hashable)

SEARCH_STREAM = 4_242
"""Mixed into a search episode's env seed: apart from the test trajectories' streams (slackrl.evaluation.episodes)."""
CHECK_SEEDS = (0, 1, 2)
"""The training seeds of `impedance-small`, whose Vanilla test trajectories the picks are tested on."""


def successive_halving(arms: Sequence[Arm], budget: int, pull: Callable[[Arm], float]) -> tuple[Arm, int]:
    """The arm of the best mean sample after successive halving within ``budget`` pulls, and the pulls spent.

    Each round gives every surviving arm ``max(1, left // (survivors · rounds left))`` pulls, with ``rounds left`` =
    ⌈log₂ survivors⌉, and keeps the better ⌈half⌉ by the mean of all its samples so far. A round the budget cannot
    pay for is not started; the best mean among the survivors is then the pick."""
    if budget < len(arms):
        raise ValueError(f"budget {budget}: expected at least one pull per arm ({len(arms)} arms)")
    samples: dict[Arm, list[float]] = {arm: [] for arm in arms}
    survivors, spent = list(arms), 0
    while len(survivors) > 1:
        per_arm = max(1, (budget - spent) // (len(survivors) * math.ceil(math.log2(len(survivors)))))
        if spent + per_arm * len(survivors) > budget:
            break
        for arm in survivors:
            samples[arm] += [pull(arm) for _ in range(per_arm)]
        spent += per_arm * len(survivors)
        survivors = sorted(survivors, key=lambda arm: -np.mean(samples[arm]))[:math.ceil(len(survivors) / 2)]
    return max(survivors, key=lambda arm: np.mean(samples[arm])), spent


def search_episode_seed(search: int, episode: int) -> int:
    """The env seed of one episode of one search."""
    return int(np.random.SeedSequence([int(search), SEARCH_STREAM, int(episode)]).generate_state(1)[0])


def search_constant(budget: int, search: int, grid):
    """One search's pick of ``grid`` (constants) from ``budget`` fresh Vanilla episodes."""
    from slackrl.tasks.impedance import VariableImpedanceEnv
    from slackrl.tasks.schedules import rollout

    env = VariableImpedanceEnv()
    episodes = iter(range(budget))

    def pull(arm) -> float:
        return rollout(arm, env, search_episode_seed(search, next(episodes)))["return"]

    pick, _ = successive_halving(grid, budget, pull)
    env.close()
    return pick


def check_trajectories(test_episodes: int) -> list[int]:
    """The env seeds of the learning check's Vanilla test trajectories."""
    from slackrl.evaluation.episodes import episode_seed

    return [episode_seed(seed, episode, "vanilla") for seed in CHECK_SEEDS for episode in range(test_episodes)]


def study(budgets: Sequence[int], searches: int, test_episodes: int, grid=None) -> str:
    """The markdown table: per budget, the picks of ``grid`` (default: the scripted 5 × 5 grid), their mean Vanilla
    return on the check's trajectories and the share of the gap they close."""
    from slackrl.tasks.schedules import BEST_CONSTANT, FIXED, constant_grid, evaluate

    grid, seeds = grid or constant_grid(), check_trajectories(test_episodes)
    tested: dict = {}

    def test_return(schedule) -> float:
        if schedule not in tested:
            tested[schedule] = evaluate([schedule], seeds)[0]["return"]
        return float(tested[schedule])

    fixed, bar = test_return(FIXED), test_return(BEST_CONSTANT)
    lines = [f"On the check's {len(seeds)} Vanilla trajectories: Fixed {fixed:.2f}, the best constant"
             f" ({BEST_CONSTANT.k_p:g}, {BEST_CONSTANT.k_d:g}) {bar:.2f}, the grid's best on them"
             f" {max(test_return(c) for c in grid):.2f}.", "",
             "| Episodes | Searches | Picks (k_p, k_d): how often | Vanilla return of the pick, mean (SD) |"
             " Share of the gap, mean (min) | Picks at or above the bar |",
             "|---|---|---|---|---|---|"]
    for budget in budgets:
        picks = [search_constant(budget, search, grid) for search in range(searches)]
        returns = np.array([test_return(pick) for pick in picks])
        shares = np.array([share_of_gap(value, fixed, bar) for value in returns])
        counts = ", ".join(f"({p.k_p:g}, {p.k_d:g}): {n}" for p, n in Counter(picks).most_common())
        lines.append(f"| {budget} | {searches} | {counts} | {returns.mean():.2f} ({returns.std(ddof=1):.2f}) |"
                     f" {shares.mean():.0%} ({shares.min():.0%}) | {int((returns >= bar - 1e-9).sum())} of {searches} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, action="append", help="a training budget (repeatable; default 60, 120)")
    parser.add_argument("--searches", type=int, default=20, help="searches per budget, each with its own episodes")
    parser.add_argument("--test-episodes", type=int, default=10, help="the check's test episodes per seed")
    args = parser.parse_args(argv)
    from slackrl.tasks.schedules import constant_grid

    budgets = args.episodes or [60, 120]
    for name, value, least, why in [("--episodes", min(budgets), len(constant_grid()), " (one per constant of the grid)"),
                                    ("--searches", args.searches, 2, ""), ("--test-episodes", args.test_episodes, 1, "")]:
        if value < least:
            print(f"{name} {value}: expected at least {least}{why}", file=sys.stderr)
            return 2
    print(study(budgets, args.searches, args.test_episodes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
