"""Expands experiments into runs, claims the unfinished ones, packs them into member groups and dispatches.

Idempotent: a run is keyed by (experiment, task, method, seed, config hash). Finished runs are skipped;
pending, interrupted and orphaned (owner process gone) runs train again, from their checkpoint where
one exists. A second driver on the same database only takes runs nobody live is training.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from slackrl.algo.temperature import check_delta_bar
from slackrl.conditions import check_conditions
from slackrl.config import BOX_ONLY_FIELDS, BOX_ONLY_TEST_SETTINGS, DISCRETE_ONLY_FIELDS
from slackrl.errors import ConfigError, SlackrlError
from slackrl.experiments import Experiment
from slackrl.files.artifacts import checkpoint_path
from slackrl.files.shared_folder import check_storage_folder, place_marker
from slackrl.records import RunFailed, RunFinished, RunRecord, TaskFacts
from slackrl.store import StoreWriter, connect
from slackrl.store.filesystem import check_local_database
from slackrl.store.heartbeat import STALE_HEARTBEAT, Heartbeat, owner_alive  # noqa: F401 (both are read from here)
from slackrl.store.writer import RunRow, owner_id
from slackrl.sweep.executors import connect_backend, make_executor
from slackrl.train.checkpoint import load_checkpoint, save_checkpoint
from slackrl.train.devices import default_workers, resolve_device
from slackrl.train.envs import TaskInfo, check_task, task_conditions, task_info, task_revision
from slackrl.train.runtime import thread_plan
from slackrl.train.trainer import GroupSpec, MemberSpec


def default_group_size(device: str) -> int:
    """Members per group: small on CPU (the per-core cost barely changes with M), large on a GPU."""
    return 24 if device.startswith("cuda") else 6


def worker_threads(backend: str, workers: int, device: str, override: int | None = None) -> tuple[int, str]:
    """torch threads per job and why (:func:`~slackrl.train.runtime.thread_plan`): ``override`` (``--threads``), else
    the CPUs this process may use shared among the local workers; one on a GPU, and one on Ray, whose nodes are not
    this machine (a job asks Ray for as many CPUs as it has threads)."""
    if override is None and (backend == "ray" or device.startswith("cuda")):
        return 1, f"{workers} worker(s) × 1 torch thread ({'Ray' if backend == 'ray' else device})"
    return thread_plan(workers, override)


def validate_experiment(experiment: Experiment) -> dict[str, TaskFacts]:
    """Check every task exists, declares the test conditions asked of it, no field set for it belongs to the other
    kind of action space, and every H* gives Δ̄ ≥ 0, before anything is written; return each task's facts."""
    facts: dict[str, TaskFacts] = {}
    for spec in experiment.runs():
        check_task(spec.task)
        try:
            check_conditions(spec.task, spec.test_conditions, task_conditions(spec.task))
        except ConfigError as exc:
            raise ConfigError(f"experiment '{experiment.name}': {exc}") from None
        info = task_info(spec.task)
        facts[spec.task] = info.facts()
        where = f"experiment '{experiment.name}', task '{spec.task}': "
        check_fields_fit(experiment.keys_set_for(spec.task), info, where)
        check_fields_fit(experiment.test_settings_for(spec.task), info, where, test_settings=True)
        try:
            check_delta_bar(info.act_dim, spec.config.entropy_target(info.act_dim, info.discrete), info.discrete)
        except ConfigError as exc:
            raise ConfigError(f"{where}{exc}") from None
    return facts


def check_fields_fit(keys: set[str], info: TaskInfo, where: str = "", test_settings: bool = False) -> None:
    """ConfigError when a field set for the task applies to the other kind of action space only (log σ clamps for
    discrete actions, target_entropy_fraction for Box actions; with ``test_settings``, the keys are test settings
    and the perturbation noise's amplitude and squash apply to Box actions only): rejected rather than silently
    ignored."""
    box_only = BOX_ONLY_TEST_SETTINGS if test_settings else BOX_ONLY_FIELDS
    other, kind = (box_only, "continuous (Box)") if info.discrete else (DISCRETE_ONLY_FIELDS, "discrete")
    misplaced = sorted(keys & set(other))
    if misplaced:
        space = f"Discrete({info.act_dim})" if info.discrete else f"{info.act_dim}-dimensional Box"
        table = "[experiments.NAME.task.TASK]" if test_settings else "[experiments.NAME.task.TASK.config]"
        raise ConfigError(f"{where}{misplaced[0]} applies to {kind} actions only, and this task has {space} actions:"
                          f" set it in the {table} tables of the tasks it applies to")


def split_evenly(items: Sequence, max_size: int) -> list[list]:
    """Chunks of at most ``max_size`` whose sizes differ by at most one (8 items, max 6 → 4 + 4)."""
    if not items:
        return []
    n_chunks = math.ceil(len(items) / max_size)
    base, extra = divmod(len(items), n_chunks)
    out, start = [], 0
    for i in range(n_chunks):
        size = base + (1 if i < extra else 0)
        out.append(list(items[start : start + size]))
        start += size
    return out


def plan_groups(rows: Sequence[RunRow], group_size: int, storage: str, file_prefix: str = "",
                sweep: str = "", final_checkpoint: bool = False) -> list[GroupSpec]:
    """Pack runs with equal task and settings into groups of at most ``group_size`` members (checkpoints to
    ``storage``; ``sweep`` names this dispatch, see :attr:`GroupSpec.sweep`; ``final_checkpoint``: see
    :attr:`GroupSpec.final_checkpoint`)."""
    by_key: dict[tuple, list[RunRow]] = defaultdict(list)
    for row in rows:
        by_key[row.spec.group_key].append(row)
    groups = []
    for key_rows in by_key.values():
        first = key_rows[0].spec
        for chunk in split_evenly(key_rows, group_size):
            members = tuple(
                MemberSpec(r.run_id, r.spec.method, r.spec.seed, r.checkpoint_path if r.checkpoint_path else None)
                for r in chunk
            )
            groups.append(GroupSpec(first.task, first.config, first.budget, members, storage, file_prefix, sweep,
                                    final_checkpoint))
    return groups


def continue_shorter_runs(writer: StoreWriter, rows: Sequence[RunRow], storage: Path,
                          file_prefix: str) -> tuple[list[RunRow], dict[int, int]]:
    """Start each claimed run without a checkpoint from the final checkpoint a finished run at fewer episodes kept
    (:mod:`slackrl.store.continuation`), copied to a file of its own, so it trains only the episodes beyond.
    Returns the rows and {run id: the run it continues}."""
    out, continued = [], {}
    for row in rows:
        for episodes, twin, path in ([] if row.checkpoint_path else writer.shorter_twins(row)):
            try:
                saved = load_checkpoint(path)
            except SlackrlError:  # gone or unreadable: try a shorter twin, else train from scratch
                continue
            if saved.episodes != episodes:
                continue
            own = checkpoint_path(storage, file_prefix, row.run_id, episodes)
            try:
                save_checkpoint(own, dataclasses.replace(saved, run_id=row.run_id, sweep=""))
            except OSError:  # the storage folder refuses it: train from scratch
                break
            row = writer.continue_from(row, twin, str(own), episodes)
            continued[row.run_id] = twin
            break
        out.append(row)
    return out, continued


@dataclass
class SweepOptions:
    """How to run a sweep (none of this changes a run's identity)."""

    backend: str = "local"
    workers: int | None = None
    group_size: int | None = None
    device: str = "auto"
    address: str | None = None
    results_dir: str = "results"  # policies go to its policies/, on the driver's disk
    keep_checkpoints: bool = False
    file_prefix: str = ""  # policy and checkpoint file names start with it (the database's name, from the CLI)
    retry_failed: bool = False
    storage: str | None = None  # checkpoints go to its checkpoints/ (every node mounts it); None: results_dir
    allow_network_db: bool = False  # a database on NFS and the like is refused unless this is set
    threads: int | None = None  # torch threads per worker (--threads); None: the usable CPUs shared among workers


@dataclass
class SweepSummary:
    """What a sweep did."""

    experiment: str
    total: int = 0
    trained: list[int] = field(default_factory=list)
    skipped_finished: int = 0
    skipped_failed: int = 0
    busy_elsewhere: int = 0
    continued: dict[int, int] = field(default_factory=dict)
    """{run id: the finished run at fewer episodes it continues from} (:func:`continue_shorter_runs`)."""
    finished: list[int] = field(default_factory=list)
    failed: dict[int, str] = field(default_factory=dict)
    interrupted: bool = False


def positive_option(flag: str, value: int | None, default: int) -> int:
    """``value`` (``default`` when not given); ConfigError unless it is a positive integer (0 is not 'the default')."""
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"{flag} {value}: expected a positive integer")
    return value


def run_experiment(
    experiment: Experiment,
    db_path: str,
    options: SweepOptions,
    on_records: Callable[[list[RunRecord]], None] | None = None,
    on_plan: Callable[[list[RunRow]], None] | None = None,
    on_layout: Callable[[str], None] | None = None,
) -> SweepSummary:
    """Train every unfinished run of ``experiment``; records are written to ``db_path`` as they arrive.
    ``on_layout`` hears how the work is laid out (workers × torch threads, and what set the thread count)."""
    experiment = experiment.with_task_facts(task_revision, task_conditions)
    task_facts = validate_experiment(experiment)
    device = resolve_device(options.device)
    check_local_database(db_path, options.allow_network_db)
    storage = check_storage_folder(options.storage) if options.storage else Path(options.results_dir).absolute()
    group_size = positive_option("--group-size", options.group_size, default_group_size(device))
    max_workers = positive_option("--workers", options.workers, default_workers(device))
    if options.threads is not None:
        positive_option("--threads", options.threads, 1)
    connect_backend(options.backend, options.address, device)  # everything that can be refused is, before the database
    conn = connect(db_path)
    storage.mkdir(parents=True, exist_ok=True)
    writer = StoreWriter(conn, keep_checkpoints=options.keep_checkpoints, file_prefix=options.file_prefix,
                         results_dir=Path(options.results_dir).absolute(), storage=storage)
    summary = SweepSummary(experiment.name)
    sweep = uuid.uuid4().hex[:16]
    marker = None
    try:
        rows = writer.register(experiment, experiment.runs(), task_facts)
        summary.total = len(rows)
        claim = writer.claim(rows, owner_id(), options.retry_failed)
        claimed, summary.continued = continue_shorter_runs(writer, claim.runs, storage, options.file_prefix)
        summary.trained = [r.run_id for r in claimed]
        summary.skipped_finished, summary.skipped_failed = claim.skipped_finished, claim.skipped_failed
        summary.busy_elsewhere = claim.busy_elsewhere
        if on_plan:
            on_plan(claimed)
        groups = plan_groups(claimed, group_size, str(storage), options.file_prefix, sweep, options.keep_checkpoints)
        workers = min(max_workers, max(len(groups), 1))
        threads, layout = worker_threads(options.backend, workers, device, options.threads)
        if on_layout:
            on_layout(layout)
        executor = make_executor(options.backend, workers, device, threads, options.address)

        def write(records: list[RunRecord]) -> None:
            writer.write(records)
            for record in records:  # what the writer stored: a finished run whose policy was lost is failed
                if isinstance(record, (RunFinished, RunFailed)):
                    status, error = writer.outcome(record.run_id)
                    if status == "finished" and isinstance(record, RunFinished):
                        summary.finished.append(record.run_id)
                    elif status == "failed":
                        summary.failed[record.run_id] = error or ""
            if on_records:
                on_records(records)

        try:
            if groups:
                marker = place_marker(storage, sweep)
                with Heartbeat(db_path, owner_id()):
                    executor.run(groups, write)
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            writer.release(summary.trained, "interrupted", "stopped before the run finished")
    finally:
        conn.close()
        if marker is not None:
            marker.unlink(missing_ok=True)
    return summary
