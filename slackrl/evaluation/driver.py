"""`slackrl eval`: find finished runs lacking a test set with the requested settings and test them: deterministic
(and perturbed) tests, and the test conditions each run's task lists, with a baseline run per seed for a baseline
condition (the Fixed impedance of the variable-impedance task)."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from slackrl.conditions import BASELINE_METHOD, TestCondition, check_conditions
from slackrl.config import SQUASHES, check_choice
from slackrl.errors import ConfigError, DatabasePathError, SlackrlError
from slackrl.evaluation.episodes import EvalRequest, batch_requests
from slackrl.experiments import baseline_config, check_seeds, config_hash
from slackrl.records import RunFailed, RunRecord, TaskFacts, TestFailed, TestSetDone
from slackrl.store import StoreWriter, connect, results
from slackrl.store.filesystem import check_local_database
from slackrl.sweep.executors import connect_backend, make_executor
from slackrl.sweep.scheduler import positive_option
from slackrl.train.devices import default_workers, resolve_device
from slackrl.train.envs import task_conditions


@dataclass
class EvalSummary:
    """What an eval did."""

    tested: list[tuple[int, str]] = field(default_factory=list)
    skipped: int = 0
    errors: dict[int, str] = field(default_factory=dict)
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)
    """One line per kind of test added beside stored ones of another size."""


def plan_requests(db: str, experiment: str | None, episodes: int | None, perturb: bool,
                  run_id: int | None = None, perturb_squash: str | None = None) -> tuple[list[EvalRequest], int]:
    """Requests for every finished run (of ``experiment``, or just ``run_id``) lacking them; and how many were skipped.

    The perturbation's squash: see :func:`_perturb_squash`."""
    if perturb_squash is not None:
        check_choice(perturb_squash, SQUASHES, "--perturb-squash")
    runs = results.runs(db, experiment)
    if run_id is not None:
        runs = runs[runs.run_id == run_id]
        if runs.empty:
            raise ConfigError(f"unknown run {run_id} in {db} (see `slackrl runs`)")
    finished = runs[runs.status == "finished"]
    if finished.empty:
        where = f" of experiment '{experiment}'" if experiment else ""
        raise SlackrlError(f"no finished runs{where} in {db} to test (train first; see `slackrl status`)")
    have = _existing_test_sets(results.tests(db, experiment))
    requests, skipped = [], 0
    for run in finished.itertuples():
        for kind, p, amplitude, n, squash, condition in wanted_tests(run, episodes, perturb, perturb_squash):
            if (run.run_id, kind, p, amplitude, n, squash) in have:
                skipped += 1
                continue
            if run.method == BASELINE_METHOD:
                requests.append(EvalRequest(run.run_id, int(run.seed), "", kind, p, amplitude, n, run.task,
                                            "baseline", squash, env_kwargs=condition.env_items, traced=1))
                continue
            if not run.policy_path:
                raise SlackrlError(f"run {run.run_id} is finished but has no policy file recorded")
            source = "sb3" if run.origin == "imported" else "slackrl"
            requests.append(EvalRequest(run.run_id, int(run.seed), run.policy_path, kind, p, amplitude, n, run.task,
                                        source, squash,
                                        policy=_read_policy(run.policy_path) if source == "slackrl" else None,
                                        env_kwargs=condition.env_items if condition else (),
                                        traced=1 if condition else 0))
    return requests, skipped


def run_conditions(run) -> list[TestCondition]:
    """The declared test conditions a run's config lists; ConfigError naming the allowed ones for any other."""
    declared = task_conditions(run.task)
    names = check_conditions(run.task, run.config["test"].get("conditions", []), declared)
    return [declared[name] for name in names]


def wanted_tests(run, episodes: int | None, perturb: bool,
                 perturb_squash: str | None = None) -> list[tuple[str, float, float, int, str, TestCondition | None]]:
    """(kind, p, amplitude, episodes, perturb_squash, condition) of each test set one finished run should have:
    deterministic (and perturbed) and each of its test conditions where a policy acts; a baseline run (method
    'fixed') only its baseline conditions."""
    test = run.config["test"]
    n = episodes or int(test["episodes"])
    baseline = run.method == BASELINE_METHOD
    wanted: list[tuple[str, float, float, int, str, TestCondition | None]] = []
    if not baseline:
        wanted.append(("deterministic", 0.0, 0.0, n, "", None))
        if perturb:
            squash = _perturb_squash(run, perturb_squash)
            wanted.append(("perturbed", float(test["perturb_p"]), float(test["perturb_amplitude"]), n, squash, None))
    for condition in run_conditions(run):
        if condition.baseline == baseline:
            wanted.append((condition.stored_kind, 0.0, 0.0, episodes or condition.episodes or int(test["episodes"]),
                           "", condition))
    return wanted


@dataclass(frozen=True)
class PendingBaseline:
    """A baseline run to register, or to join to more configs."""

    experiment: str
    resolved: dict
    facts: TaskFacts | None
    alongside: tuple[int, ...]
    """The finished trained runs it is compared with."""


def pending_baselines(db: str, experiment: str | None) -> list[PendingBaseline]:
    """The baseline runs (one per experiment, task, seed and test settings) that finished trained runs listing a
    baseline condition need and the database lacks, or that a config holding those runs does not hold yet."""
    runs = results.runs(db, experiment)
    trained = runs[(runs.status == "finished") & (runs.method != BASELINE_METHOD)]
    grouped: dict[tuple[str, str], PendingBaseline] = {}
    for run in trained.itertuples():
        if not any(c.baseline for c in run_conditions(run)):
            continue
        test = run.config["test"]
        resolved = baseline_config(run.task, int(run.seed), int(test["episodes"]), test["conditions"],
                                   int(run.config.get("task_revision", 0)))
        key = (run.experiment, config_hash(resolved))
        known = grouped.get(key)
        facts = (TaskFacts(int(run.act_dim), str(run.simulator),
                           run.action_space if isinstance(run.action_space, str) else "box")
                 if pd.notna(run.act_dim) else None)
        grouped[key] = PendingBaseline(run.experiment, resolved, facts,
                                       (*(known.alongside if known else ()), int(run.run_id)))
    links = results.config_runs(db, experiment)
    held = links.groupby("run_id")["config_hash"].agg(set).to_dict()
    registered = dict(zip(zip(runs.experiment, runs.config_hash), runs.run_id))
    pending = []
    for key, baseline in grouped.items():
        wanted = set().union(*(held.get(r, set()) for r in baseline.alongside))
        if key not in registered or not wanted <= held.get(registered[key], set()):
            pending.append(baseline)
    return pending


def _perturb_squash(run, chosen: str | None) -> str:
    """The map of a run's perturbation noise: ``chosen`` (--perturb-squash), else the run's recorded test setting,
    else (runs recorded before there was one) the run's own squash; '' for a discrete run, whose perturbation is a
    uniformly random action (ConfigError when --perturb-squash asks for a map anyway)."""
    if run.action_space == "discrete":
        if chosen is not None:
            raise ConfigError(f"--perturb-squash applies to continuous (Box) actions only, and run {run.run_id}"
                              f" ({run.task}) has Discrete({int(run.act_dim)}) actions: leave it out, or pick Box runs with --run")
        return ""
    test, train = run.config["test"], run.config.get("train") or {}
    return chosen or test.get("perturb_squash") or train.get("squash", "tanh")


def _read_policy(path: str) -> bytes | None:
    """A policy file's bytes, to send to whichever node tests it; None when unreadable (the test reports why)."""
    try:
        return Path(path).read_bytes()
    except OSError:
        return None


def _existing_test_sets(tests) -> set[tuple]:
    """(run_id, kind, p, amplitude, episodes, perturb_squash) of every stored test set."""
    if tests.empty:
        return set()
    sizes = tests.groupby(["test_set_id", "run_id", "kind", "p", "amplitude", "perturb_squash"]).size()
    return {(int(r), k, float(p), float(a), int(n), q) for (_, r, k, p, a, q), n in sizes.items()}


def beside_other_sizes(tests: pd.DataFrame, requests: list[EvalRequest]) -> list[str]:
    """A line per (kind, size) of new test sets that join stored sets of the same kind of another size: they are
    another test protocol, which the report does not mix in."""
    if tests.empty or not requests:
        return []
    sizes = tests.groupby(["run_id", "kind", "test_set_id"]).size()
    stored: dict[tuple[int, str], set[int]] = {}
    for (run, kind, _), n in sizes.items():
        stored.setdefault((int(run), kind), set()).add(int(n))
    groups: dict[tuple[str, int], tuple[set[int], set[int]]] = {}
    for r in requests:
        other = stored.get((r.run_id, r.kind), set()) - {r.episodes}
        if other:
            runs, seen = groups.setdefault((r.kind, r.episodes), (set(), set()))
            runs.add(r.run_id)
            seen.update(other)
    return [f"adding {n}-episode {kind} tests to {len(runs)} run{'s' if len(runs) != 1 else ''} that have"
            f" {'/'.join(map(str, sorted(seen)))}-episode ones: a separate test set; the report shows the"
            f" experiment's test_episodes unless asked with `slackrl report --tests {n}`"
            for (kind, n), (runs, seen) in groups.items()]


def run_eval(db: str, experiment: str | None = None, episodes: int | None = None, perturb: bool = False,
             backend: str = "local", workers: int | None = None, device: str = "cpu", address: str | None = None,
             run_id: int | None = None, perturb_squash: str | None = None,
             allow_network_db: bool = False) -> EvalSummary:
    """Test every finished run that lacks the requested tests; results go to the database as they arrive."""
    if episodes is not None and episodes <= 0:
        raise ConfigError(f"--test-episodes {episodes}: expected a positive integer")
    positive_option("--workers", workers, 1)
    if not Path(db).is_file():
        raise DatabasePathError(f"database {db} does not exist (train something first, or pass --db PATH)")
    check_local_database(db, allow_network_db)
    baselines = pending_baselines(db, experiment) if run_id is None else []
    requests, skipped = plan_requests(db, experiment, episodes, perturb, run_id, perturb_squash)
    summary = EvalSummary(skipped=skipped, notes=beside_other_sizes(results.tests(db, experiment), requests))
    if not requests and not baselines:
        return summary
    device = resolve_device(device)
    connect_backend(backend, address, device)  # a cluster that cannot be reached is refused before the database is written
    conn = connect(db)
    try:
        return _test(StoreWriter(conn), db, experiment, episodes, perturb, backend, workers, device, address, run_id,
                     perturb_squash, baselines, requests, summary)
    finally:
        conn.close()


def _test(writer: StoreWriter, db: str, experiment: str | None, episodes: int | None, perturb: bool, backend: str,
          workers: int | None, device: str, address: str | None, run_id: int | None, perturb_squash: str | None,
          baselines: list[PendingBaseline], requests: list[EvalRequest], summary: EvalSummary) -> EvalSummary:
    """Register the pending baselines (then plan again, with their tests), run the requests, store the results."""
    if baselines:
        for b in baselines:
            writer.register_baseline(b.experiment, b.resolved, b.facts, b.alongside)
        requests, summary.skipped = plan_requests(db, experiment, episodes, perturb, run_id, perturb_squash)
    if not requests:
        return summary
    n_workers = workers or default_workers(device)
    jobs = batch_requests(requests, n_workers)
    executor = make_executor(backend, len(jobs), device, 1, address)

    policies = {r.run_id: r.policy_path for r in requests}

    def write(records: list[RunRecord]) -> None:
        records = [unusable_as_failed(r, policies.get(r.run_id, "")) for r in records]
        writer.write(records)
        for r in records:
            if isinstance(r, TestSetDone):
                summary.tested.append((r.run_id, r.kind))
            elif isinstance(r, (TestFailed, RunFailed)):
                summary.errors[r.run_id] = r.error

    try:
        executor.run(jobs, write)
    except KeyboardInterrupt:
        summary.interrupted = True
    return summary


def unusable_as_failed(record: RunRecord, policy_path: str) -> RunRecord:
    """A test set with a non-finite return becomes that run's failed test with the reason (nothing of it is stored;
    the other runs' test sets are); any other record stays as it is."""
    if not isinstance(record, TestSetDone):
        return record
    for episode, (episode_return, *_) in enumerate(record.rows):
        if not math.isfinite(float(episode_return)):
            where = f"policy file {policy_path}" if policy_path else f"run {record.run_id}"
            return TestFailed(record.run_id, error=f"{where}: test episode {episode} of its {record.kind} test returned"
                                                   f" {episode_return}: not stored")
    return record


SB3_METHOD = "sb3-sac"


def import_sb3(db: str, model: str | Path, task: str, seed: int, experiment: str | None = None,
               episodes: int | None = None, workers: int | None = 1) -> tuple[int, EvalSummary]:
    """Store an SB3 SAC model as a finished run of method 'sb3-sac' (origin 'imported') and run its deterministic
    and perturbed tests, with the experiment's settings for ``task`` (p, amplitude, test episodes); return its run
    id and what was tested. ``experiment`` defaults to the only one in the database."""
    from slackrl.config import default_perturb_p, resolve_task_name
    from slackrl.train.envs import check_task, task_info
    from slackrl.train.sb3_actor import load_sb3_actor

    if episodes is not None and episodes <= 0:
        raise ConfigError(f"--test-episodes {episodes}: expected a positive integer")
    check_seeds([seed], "--seed")
    check_task(task)
    task = resolve_task_name(task)
    info = task_info(task)
    _, meta = load_sb3_actor(model)
    if (meta["obs_dim"], meta["act_dim"]) != (info.obs_dim, info.act_dim):
        raise ConfigError(f"{model}: an SB3 model for {meta['obs_dim']} observations and {meta['act_dim']} actions;"
                          f" {task} has {info.obs_dim} and {info.act_dim}")
    conn = connect(db)
    try:
        known = results.experiments(conn).set_index("name")["config"]
        names = list(known.index)
        if experiment is None:
            if len(names) != 1:
                raise ConfigError(f"--import-sb3: name the experiment to add the baseline to with --experiment"
                                  f" ({'known: ' + ', '.join(names) if names else 'the database has none yet'})")
            experiment = names[0]
        stored = known.get(experiment, {})
        settings = (stored.get("per_task") or {}).get(task) or {}
        p = settings.get("perturb_p")
        amplitude = settings.get("perturb_amplitude")
        resolved = {
            "task": task, "method": SB3_METHOD, "seed": int(seed),
            "budget": {"unit": "steps", "amount": meta["num_timesteps"]},
            "import": {"format": "sb3", "sha256": hashlib.sha256(Path(model).read_bytes()).hexdigest(),
                       **{k: meta[k] for k in ("sb3_version", "hidden", "activation")}},
            "test": {"episodes": int(stored.get("test_episodes", 100)),
                     "perturb_p": float(default_perturb_p(task) if p is None else p),
                     "perturb_amplitude": float(stored.get("perturb_amplitude", 0.2) if amplitude is None else amplitude)},
        }
        run_id = StoreWriter(conn).register_imported(experiment, resolved, str(Path(model).resolve()), info.facts())
    finally:
        conn.close()
    return run_id, run_eval(db, experiment, episodes, True, "local", workers, "cpu", None, run_id)
