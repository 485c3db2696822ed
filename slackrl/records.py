"""What workers emit and the single database writer consumes: plain, picklable records."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol


@dataclass(frozen=True)
class TaskFacts:
    """What the store keeps about a run's task, learnt from its environment at registration."""

    act_dim: int
    """|A|: the action dimension, or the number of actions of a discrete task."""
    simulator: str
    """'MuJoCo', 'PyBullet', 'MinAtar' or 'Other' (the row of the report's per-task figures)."""
    action_space: str = "box"
    """'box' (|A| dimensions) or 'discrete' (|A| actions)."""


@dataclass(frozen=True)
class Record:
    """One event of one run, applied to the database by the single writer. ``kind`` is one of

    - ``started``: a trainer took the run (payload: ``resumed_from_episode``, ``checkpoint`` it resumed from,
      ``precision`` and ``compile`` ('on' | 'off') the run's config resolved to on the trainer's device,
      ``node`` it runs on: the Ray node id under Ray, the host name otherwise);
    - ``episode``: one training episode's row (env_step, episode_return, length, log_pi, action_norm, alpha,
      delta, the mean losses, wall_time);
    - ``checkpoint``: a checkpoint file was written (``path``, ``episode``);
    - ``finished``: the budget is spent (``policy``: the policy file's bytes, which the driver writes beside its
      database; or ``policy_path``, a file already written; ``episodes``, ``env_steps``);
    - ``failed``: the run stopped on an error (``error``, one line; ``checkpoint_unreachable`` when the checkpoint
      it was to resume from is missing, so that ``--retry-failed`` starts it over);
    - ``interrupted``: the run was stopped before finishing (Ctrl-C, a lost worker), resumable;
    - ``test_set``: a complete policy test (``kind``, ``p``, ``amplitude``, ``rows``; optionally ``metrics``, one
      {name: value} per episode, and ``traces``, {episode: {signal: per-step values}});
    - ``test_failed``: a policy test could not run (``error``; reported, nothing stored).
    """

    kind: str
    run_id: int
    payload: dict[str, Any] = field(default_factory=dict)


class Sink(Protocol):
    """Where a trainer sends its records (a queue to the driver, a list in tests, the writer itself)."""

    def emit(self, record: Record) -> None: ...


class ListSink:
    """Collects records in memory (tests, and runs without a database)."""

    def __init__(self) -> None:
        self.records: list[Record] = []

    def emit(self, record: Record) -> None:
        self.records.append(record)

    def of_kind(self, kind: str) -> list[Record]:
        return [r for r in self.records if r.kind == kind]


class CallbackSink:
    """Forwards every record to a callable (the driver's writer)."""

    def __init__(self, callback: Callable[[Record], None]) -> None:
        self.callback = callback

    def emit(self, record: Record) -> None:
        self.callback(record)
