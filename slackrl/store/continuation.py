"""A longer budget continues a finished run: which stored run a new run extends.

Raising an experiment's ``episodes`` makes new runs (the budget is part of a run's identity), whose first episodes
would come out bit-identical to the finished runs at the shorter budget. When such a run kept the checkpoint of its
final state (``slackrl train --keep-checkpoints``), the new run starts from it and trains only the episodes beyond.
That is exact: the budget shapes nothing of training but its end and the replay buffer's capacity, and a ring that
never filled grows without changing a row or a draw (:meth:`slackrl.algo.buffer.ReplayBuffer.load_member_state`).
Step budgets are not continued: a run at a step budget stops mid-episode, where the longer run would go on.
"""

from __future__ import annotations

from typing import Any, Mapping

NOT_TRAINING = ("budget", "test")
"""Parts of a run's resolved config that do not shape its training up to its end."""


def shorter_budget(new: Mapping[str, Any], stored: Mapping[str, Any]) -> int | None:
    """The episodes of ``stored`` (a finished run's resolved config) when it is the run ``new`` describes cut to
    fewer episodes — every field that shapes training equal — else None."""
    new_budget, old_budget = new.get("budget") or {}, stored.get("budget") or {}
    if new_budget.get("unit") != "episodes" or old_budget.get("unit") != "episodes":
        return None
    amount = old_budget.get("amount")
    if not isinstance(amount, int) or not 0 < amount < new_budget.get("amount", 0):
        return None
    def training(config: Mapping[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in config.items() if k not in NOT_TRAINING}
    return amount if training(new) == training(stored) else None
