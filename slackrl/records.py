"""What workers emit and the single database writer consumes: one frozen dataclass per kind of event.

A process boundary (a pipe to the driver, a Ray queue) carries each record as a :class:`Record` envelope, the
same form as before the typed records: its kind, its run and a payload whose keys are the record's field names
(:func:`to_wire`, :func:`from_wire`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Mapping, Protocol, Sequence, TypeAlias, TypeVar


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
class RunStarted:
    """A trainer took the run."""

    wire_kind: ClassVar[str] = "started"
    run_id: int
    resumed_from_episode: int | None = None
    """The episode it resumed at (None: a fresh start; its stored episodes are replaced)."""
    checkpoint: str | None = None
    """The checkpoint it resumed from (None: none)."""
    env_steps: int = 0
    """Env steps already done when it started (those of the checkpoint)."""
    precision: str | None = None
    """The precision its config resolved to on the trainer's device."""
    compile: str | None = None
    """Whether its update runs compiled on the trainer's device: what ``compile`` resolved to ('on' | 'off')."""
    node: str | None = None
    """Where it trains: the Ray node id under Ray, the host name otherwise."""


@dataclass(frozen=True)
class EpisodeEnded:
    """One training episode's row of the ``episodes`` table (losses and Δ: means over the episode's updates)."""

    wire_kind: ClassVar[str] = "episode"
    run_id: int
    episode: int
    env_step: int
    episode_return: float
    length: int
    log_pi: float = math.nan
    """Mean ln π of the sampled actions (NaN before learning starts)."""
    action_norm: float = math.nan
    """Mean ‖a‖₂/√|A|."""
    alpha: float = math.nan
    wall_time: float = 0.0
    """Seconds since the run started (over all its restarts)."""
    critic_loss: float = math.nan
    actor_loss: float = math.nan
    alpha_loss: float = math.nan
    delta_loss: float = math.nan
    """NaN for a SAC member (it has no Δ); every loss is NaN for an episode without updates."""
    delta: float = math.nan
    nu_optimizer: float = math.nan
    """Median ν of the optimiser's parameter tensors (NaN: an optimiser without ν, or before its first step)."""
    nu_target: float = math.nan
    """Median ν of the target rule's parameter tensors (NaN: a rule without ν)."""


@dataclass(frozen=True)
class CheckpointSaved:
    """A member checkpoint file was written."""

    wire_kind: ClassVar[str] = "checkpoint"
    run_id: int
    path: str
    episode: int


@dataclass(frozen=True)
class RunFinished:
    """The budget is spent."""

    wire_kind: ClassVar[str] = "finished"
    run_id: int
    episodes: int = 0
    env_steps: int = 0
    policy: bytes | None = None
    """The policy file's bytes, which the driver writes beside its database."""
    policy_path: str | None = None
    """Or a policy file already written (a record without bytes)."""


@dataclass(frozen=True)
class RunFailed:
    """The run stopped on an error."""

    wire_kind: ClassVar[str] = "failed"
    run_id: int
    error: str = "unknown error"
    """One line."""
    checkpoint_unreachable: bool = False
    """The checkpoint it was to resume from is missing, so that ``--retry-failed`` starts it over."""
    job_crash: bool = False
    """The whole job (worker process, Ray task) died, not this run alone."""
    traceback: str | None = None


@dataclass(frozen=True)
class RunInterrupted:
    """The run was stopped before finishing (Ctrl-C, a lost worker); it is resumable."""

    wire_kind: ClassVar[str] = "interrupted"
    run_id: int
    error: str = "interrupted"


@dataclass(frozen=True)
class TestSetDone:
    """A complete policy test."""

    __test__: ClassVar[bool] = False  # not a pytest test class
    wire_kind: ClassVar[str] = "test_set"
    run_id: int
    kind: str
    """The test: 'deterministic', 'perturbed' or a task's named condition."""
    p: float
    amplitude: float
    rows: Sequence[tuple[Any, ...]] = ()
    """(episode_return, length, action_norm[, log_pi[, entropy[, sampled_log_pi]]]) per episode."""
    perturb_squash: str = ""
    metrics: Sequence[Mapping[str, float]] = ()
    """One {name: value} per episode (the task's episode metrics)."""
    traces: Mapping[int, Mapping[str, Sequence[float]]] = field(default_factory=dict)
    """{episode: {signal: per-step values}} for the traced episodes."""


@dataclass(frozen=True)
class TestFailed:
    """A policy test could not run (reported, nothing stored)."""

    __test__: ClassVar[bool] = False
    wire_kind: ClassVar[str] = "test_failed"
    run_id: int
    error: str = "unknown error"


RunRecord: TypeAlias = (RunStarted | EpisodeEnded | CheckpointSaved | RunFinished | RunFailed | RunInterrupted
                        | TestSetDone | TestFailed)
"""Every record a worker may emit."""
RECORD_TYPES: dict[str, type[RunRecord]] = {
    t.wire_kind: t for t in (RunStarted, EpisodeEnded, CheckpointSaved, RunFinished, RunFailed, RunInterrupted,
                             TestSetDone, TestFailed)}
"""Wire kind -> its record type."""
R = TypeVar("R", bound=RunRecord)


@dataclass(frozen=True)
class Record:
    """The wire form of a record: its kind (a key of :data:`RECORD_TYPES`), its run and its other fields."""

    kind: str
    run_id: int
    payload: dict[str, Any] = field(default_factory=dict)


def to_wire(record: RunRecord) -> Record:
    """The envelope that carries ``record`` through a pipe or a Ray queue."""
    payload = {f.name: getattr(record, f.name) for f in dataclasses.fields(record) if f.name != "run_id"}
    return Record(record.wire_kind, record.run_id, payload)


def from_wire(wire: Record) -> RunRecord:
    """The typed record a :class:`Record` envelope carries; ValueError naming what is wrong with a malformed one."""
    kind = RECORD_TYPES.get(wire.kind)
    if kind is None:
        raise ValueError(f"record kind {wire.kind!r}: expected one of {', '.join(RECORD_TYPES)}")
    try:
        return kind(run_id=wire.run_id, **wire.payload)
    except TypeError as exc:
        raise ValueError(f"{wire.kind!r} record of run {wire.run_id}: {exc}") from None


class Sink(Protocol):
    """Where a trainer sends its records (a queue to the driver, a list in tests, the writer itself)."""

    def emit(self, record: RunRecord) -> None: ...


class ListSink:
    """Collects records in memory (tests, and runs without a database)."""

    def __init__(self) -> None:
        self.records: list[RunRecord] = []

    def emit(self, record: RunRecord) -> None:
        self.records.append(record)

    def of_type(self, kind: type[R]) -> list[R]:
        """The records of one type, in the order they came."""
        return [r for r in self.records if isinstance(r, kind)]


class CallbackSink:
    """Forwards every record to a callable (the driver's writer)."""

    def __init__(self, callback: Callable[[RunRecord], None]) -> None:
        self.callback = callback

    def emit(self, record: RunRecord) -> None:
        self.callback(record)
