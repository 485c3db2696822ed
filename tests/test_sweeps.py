"""Sweeps: expansion, grouping and config hashes; real sweeps on the local pool and on Ray; a failing member."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import numpy as np
import pytest

from slackrl.config import TrainConfig, build_config
from slackrl.experiments import Budget, Experiment, RunSpec, TaskSettings, config_hash, load_experiments
from slackrl.records import CheckpointSaved, EpisodeEnded, RunFinished, RunRecord
from slackrl.store.writer import RunRow
from slackrl.sweep.scheduler import SweepOptions, plan_groups, run_experiment, split_evenly
from tests.dbcheck import assert_contiguous, assert_no_duplicates, integrity, read_episodes, read_runs

TINY = {"hidden": [32, 32], "batch_size": 32, "learning_starts": 50, "checkpoint_every": 1}
PENDULUM, MOUNTAIN_CAR = "Pendulum-v1", "MountainCarContinuous-v0"
# the sweeps' second task: MuJoCo, other shapes (4-d observations), and episodes that end early by termination
INVERTED = "InvertedPendulum-v5"
INVERTED_MAX_STEPS = 1000
STEPS_BUDGET = 300
FAULT_TASK = "tests.fault_envs:NaNRewardPendulum-v0"


# ----------------------------------------------------------------------------- helpers
def sweep_experiment(name: str) -> Experiment:
    """2 tasks × 2 methods × 2 seeds: Pendulum by episodes (a checkpoint at episode 1), InvertedPendulum by steps."""
    return Experiment(
        name=name,
        tasks=(PENDULUM, INVERTED),
        methods=("sac", "slack"),
        seeds=(0, 1),
        budget=Budget("episodes", 2),
        overrides=TINY,
        per_task={INVERTED: TaskSettings(budget=Budget("steps", STEPS_BUDGET))},
        test_episodes=2,
    )


def run_sweep(experiment: Experiment, db: Path, options: SweepOptions):
    """run_experiment, also returning every record the writer got (to check the trainers' own counts)."""
    seen: list[RunRecord] = []
    summary = run_experiment(experiment, str(db), options, on_records=seen.extend)
    return summary, seen


def check_finished_sweep(experiment: Experiment, db: Path, results_dir: Path, summary, records: list[RunRecord]) -> None:
    runs = read_runs(db)
    episodes = read_episodes(db)
    assert len(runs) == 8
    assert summary.failed == {} and not summary.interrupted
    assert sorted(summary.finished) == sorted(runs) == sorted(summary.trained)
    finished = {r.run_id: r for r in records if isinstance(r, RunFinished)}
    assert sorted(finished) == sorted(runs)
    checkpointed = {r.run_id for r in records if isinstance(r, CheckpointSaved)}
    for run_id, run in runs.items():
        assert run["status"] == "finished", run
        assert run["error"] is None
        assert run["policy_path"] and Path(run["policy_path"]).is_file()
        assert run["checkpoint_path"] is None  # removed at the end (no --keep-checkpoints)
        rows = episodes.get(run_id, [])
        assert_contiguous(rows)
        assert finished[run_id].episodes == len(rows)  # every episode the trainer counted is stored, once
        assert len([r for r in records if r.run_id == run_id and isinstance(r, EpisodeEnded)]) == len(rows)
        if run["task"] == PENDULUM:  # episodes budget: exactly 2 episodes of 200 steps
            assert [r[4] for r in rows] == [200, 200]
            assert [r[2] for r in rows] == [200, 400]
            assert finished[run_id].env_steps == 400
            assert run_id in checkpointed
        else:  # steps budget: exactly 300 env steps; every episode completed within them is stored, none past them
            assert finished[run_id].env_steps == STEPS_BUDGET
            assert len(rows) >= 2  # a barely trained policy topples the pole long before 300 steps
            assert all(0 < r[4] <= INVERTED_MAX_STEPS for r in rows)
            assert rows[-1][2] <= STEPS_BUDGET
        assert all(np.isfinite(r[3]) for r in rows)
    assert_no_duplicates(db)
    assert integrity(db) == "ok"
    assert checkpointed and sorted((results_dir / "checkpoints").glob("*")) == []  # none outlives its finished run
    # a rerun is idempotent: nothing trains and no row changes
    again = run_experiment(experiment, str(db), SweepOptions(backend="local", workers=1, device="cpu",
                                                             results_dir=str(results_dir)))
    assert again.trained == [] and again.skipped_finished == 8
    assert read_episodes(db) == episodes


# ----------------------------------------------------------------------------- expansion and grouping
def test_expansion_order_and_per_task_settings():
    experiment = Experiment(
        name="x", tasks=(PENDULUM, MOUNTAIN_CAR), methods=("sac", "slack"), seeds=(0, 1, 2),
        budget=Budget("steps", 300), overrides=TINY,
        per_task={MOUNTAIN_CAR: TaskSettings(budget=Budget("episodes", 2), perturb_p=0.5, overrides={"lr": 1e-3})},
    )
    specs = experiment.runs()
    assert [(s.task, s.method, s.seed) for s in specs] == [
        (t, m, s) for t in experiment.tasks for m in experiment.methods for s in experiment.seeds
    ]
    pend, car = specs[:6], specs[6:]
    assert {s.budget for s in pend} == {Budget("steps", 300)} and {s.budget for s in car} == {Budget("episodes", 2)}
    assert {s.config.lr for s in pend} == {3e-4} and {s.config.lr for s in car} == {1e-3}
    assert {s.config.hidden for s in specs} == {(32, 32)}
    assert {s.perturb_p for s in car} == {0.5} and {s.perturb_p for s in pend} == {0.2}
    assert len({s.config_hash for s in specs}) == 12  # task, method and seed are part of the identity
    assert len({s.group_key for s in specs}) == 2  # methods and seeds share a group; tasks never do


def test_split_evenly():
    assert split_evenly([], 3) == []
    assert [len(c) for c in split_evenly(list(range(8)), 6)] == [4, 4]
    assert [len(c) for c in split_evenly(list(range(7)), 3)] == [3, 2, 2]
    assert split_evenly(list(range(5)), 5) == [[0, 1, 2, 3, 4]]
    assert split_evenly(list(range(3)), 1) == [[0], [1], [2]]
    for n in range(1, 30):
        for size in range(1, 9):
            chunks = split_evenly(list(range(n)), size)
            assert [x for c in chunks for x in c] == list(range(n))  # every item once, in order
            lengths = [len(c) for c in chunks]
            assert max(lengths) <= size and max(lengths) - min(lengths) <= 1
            assert len(chunks) == -(-n // size)  # no more chunks than needed


def test_plan_groups_packs_by_task_and_settings(tmp_path):
    experiment = Experiment(
        name="g", tasks=(PENDULUM, MOUNTAIN_CAR), methods=("sac", "slack"), seeds=(0, 1, 2, 3),
        budget=Budget("episodes", 2), overrides=TINY,
        per_task={MOUNTAIN_CAR: TaskSettings(overrides={"gamma": 0.95})},
    )
    specs = experiment.runs()
    rows = [RunRow(100 + i, spec, "pending", f"/ck/{i}.pt" if i == 3 else ("" if i == 4 else None), None)
            for i, spec in enumerate(specs)]
    groups = plan_groups(rows, 6, str(tmp_path))
    assert [len(g.members) for g in groups] == [4, 4, 4, 4]  # 8 runs per task, at most 6 → 4 + 4
    by_id = {r.run_id: r for r in rows}
    seen = []
    for group in groups:
        assert group.storage == str(tmp_path)
        for member in group.members:
            spec = by_id[member.run_id].spec
            assert (spec.task, spec.config, spec.budget) == (group.task, group.config, group.budget)
            assert (member.method, member.seed) == (spec.method, spec.seed)
            seen.append(member.run_id)
    assert sorted(seen) == sorted(by_id)
    checkpoints = {m.run_id: m.checkpoint for g in groups for m in g.members}
    assert checkpoints[103] == "/ck/3.pt"
    assert checkpoints[104] is None and checkpoints[100] is None  # '' is no checkpoint
    assert {g.config.gamma for g in groups if g.task == MOUNTAIN_CAR} == {0.95}
    assert [len(g.members) for g in plan_groups(rows, 100, str(tmp_path))] == [8, 8]
    assert [len(g.members) for g in plan_groups(rows, 1, str(tmp_path))] == [1] * 16
    assert plan_groups([], 4, str(tmp_path)) == []


# ----------------------------------------------------------------------------- config hash
def _changed(name: str, value: typing.Any, hint: typing.Any) -> typing.Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return next(a for a in args if a != value)
    if name == "target_entropy":
        return -1.5
    if name == "hidden":
        return (33, 32)
    if isinstance(value, bool):
        return not value
    if isinstance(value, int) and not isinstance(value, bool):
        return value + 1
    if isinstance(value, float):
        return value * 0.5 if value else 1.0
    raise AssertionError(f"no test value for field {name}")


def test_config_hash_changes_with_every_field():
    base_config = build_config("sb3", TINY)
    base = RunSpec("h", PENDULUM, "sac", 0, Budget("steps", 300), base_config)
    hints = typing.get_type_hints(TrainConfig)
    hashes = {"base": base.config_hash}
    for f in dataclasses.fields(TrainConfig):
        changed = dataclasses.replace(base_config, **{f.name: _changed(f.name, getattr(base_config, f.name), hints[f.name])})
        assert changed != base_config
        hashes[f.name] = dataclasses.replace(base, config=changed).config_hash
    for name, value in [("task", MOUNTAIN_CAR), ("method", "slack"), ("seed", 1), ("budget", Budget("steps", 301)),
                        ("budget", Budget("episodes", 300)), ("test_episodes", 99), ("perturb_p", 0.05),
                        ("perturb_amplitude", 0.3), ("perturb_squash", "squareplus")]:
        hashes[f"{name}={value}"] = dataclasses.replace(base, **{name: value}).config_hash
    assert len(set(hashes.values())) == len(hashes), "every field must change the hash"
    # the hash is stable: equal specs hash equally, and a value is a 16-hex-digit string
    assert RunSpec("h", PENDULUM, "sac", 0, Budget("steps", 300), build_config("sb3", TINY)).config_hash == hashes["base"]
    assert len(hashes["base"]) == 16 and int(hashes["base"], 16) >= 0
    # the experiment's name is not part of the resolved config (a run is keyed by name and hash together)
    assert dataclasses.replace(base, experiment="other").config_hash == hashes["base"]


def test_config_hash_ignores_field_order(tmp_path):
    a = tmp_path / "a.toml"
    a.write_text(
        '[experiments.x]\ntasks = ["Pendulum-v1", "MountainCarContinuous-v0"]\nmethods = ["sac", "slack"]\n'
        'seeds = [0, 1]\nsteps = 300\ntest_episodes = 5\n'
        '[experiments.x.config]\nhidden = [32, 32]\nbatch_size = 32\nlearning_starts = 50\nlr = 0.001\n'
        '[experiments.x.task.MountainCarContinuous-v0]\nperturb_p = 0.1\nsteps = 400\n'
        '[experiments.x.task.MountainCarContinuous-v0.config]\ngamma = 0.95\ntau = 0.01\n'
    )
    b = tmp_path / "b.toml"
    b.write_text(
        '[experiments.x]\ntest_episodes = 5\nsteps = 300\nseeds = [0, 1]\nmethods = ["sac", "slack"]\n'
        'tasks = ["Pendulum-v1", "MountainCarContinuous-v0"]\n'
        '[experiments.x.task.MountainCarContinuous-v0]\nsteps = 400\nperturb_p = 0.1\n'
        '[experiments.x.task.MountainCarContinuous-v0.config]\ntau = 0.01\ngamma = 0.95\n'
        '[experiments.x.config]\nlr = 0.001\nlearning_starts = 50\nbatch_size = 32\nhidden = [32, 32]\n'
    )
    c = tmp_path / "c.toml"  # one value differs (and a default spelled out, which must not matter)
    c.write_text(b.read_text().replace("lr = 0.001", "lr = 0.002\ngamma = 0.99"))
    hashes = {p.stem: [s.config_hash for s in load_experiments(p)["x"].runs()] for p in (a, b, c)}
    assert hashes["a"] == hashes["b"]
    assert len(set(hashes["a"])) == 8
    assert not set(hashes["c"]) & set(hashes["a"])  # lr differs, for the runs of both tasks
    d = tmp_path / "d.toml"  # spelling out a default leaves the resolved config, and so the hash, unchanged
    d.write_text(a.read_text().replace("lr = 0.001", "lr = 0.001\ngamma = 0.99\noptimizer = \"adam\""))
    assert [s.config_hash for s in load_experiments(d)["x"].runs()][:4] == hashes["a"][:4]
    # the canonical JSON itself is order-insensitive
    assert config_hash({"a": 1, "b": {"c": 2, "d": [1, 2]}}) == config_hash({"b": {"d": [1, 2], "c": 2}, "a": 1})
    assert config_hash({"a": 1, "b": {"c": 2, "d": [1, 2]}}) != config_hash({"a": 1, "b": {"c": 2, "d": [2, 1]}})


# ----------------------------------------------------------------------------- real sweeps
def sweep_and_check(tmp_path, backend: str, name: str) -> None:
    """The 2 × 2 × 2 sweep on ``backend`` with 2 workers and groups of 2, then every check of a finished sweep."""
    experiment = sweep_experiment(name)
    db = tmp_path / f"{name}.db"
    summary, records = run_sweep(experiment, db, SweepOptions(backend=backend, workers=2, group_size=2, device="cpu",
                                                              results_dir=str(tmp_path)))
    assert summary.total == 8
    check_finished_sweep(experiment, db, tmp_path, summary, records)


@pytest.mark.slow
def test_sweep_on_local_pool(tmp_path):
    sweep_and_check(tmp_path, "local", "pool")


@pytest.fixture
def local_ray(monkeypatch):
    try:
        import ray
    except ImportError as exc:  # the optional extra is not installed
        pytest.skip(f"ray cannot be imported ({exc}); install slackrl[ray] to run the Ray backend test")
    if ray.is_initialized():
        ray.shutdown()
    # Ray starts its workers at niceness 15: on a machine shared with other test runs they would starve
    # (a 25× slower test); at 0 they compete like the local pool's workers
    monkeypatch.setenv("RAY_worker_niceness", "0")
    # address="local": a Ray of its own, never a cluster that an earlier `ray start` on this machine left recorded
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_sweep_on_ray(tmp_path, local_ray):
    sweep_and_check(tmp_path, "ray", "ray")


@pytest.mark.slow
def test_failing_member_fails_alone(tmp_path):
    """Seed 13 gets NaN rewards after 60 steps: it fails, naming the quantity, while its group-mates (seed 0) finish."""
    experiment = Experiment(
        name="fault", tasks=(FAULT_TASK,), methods=("sac", "slack"), seeds=(0, 13), budget=Budget("episodes", 2),
        overrides=TINY, test_episodes=2,
    )
    # groups of 2 are (sac 0, sac 13) and (slack 0, slack 13): each has one faulty and one healthy member
    specs = experiment.runs()
    groups = plan_groups([RunRow(i, s, "pending", None, None) for i, s in enumerate(specs)], 2, str(tmp_path))
    assert sorted(sorted(m.seed for m in g.members) for g in groups) == [[0, 13], [0, 13]]

    db = tmp_path / "fault.db"
    summary = run_experiment(experiment, str(db), SweepOptions(backend="local", workers=2, group_size=2, device="cpu",
                                                               results_dir=str(tmp_path)))
    runs = read_runs(db)
    episodes = read_episodes(db)
    failed = {r for r, run in runs.items() if run["seed"] == 13}
    healthy = set(runs) - failed
    assert len(failed) == 2 and len(healthy) == 2
    assert set(summary.failed) == failed and sorted(summary.finished) == sorted(healthy)
    for run_id in failed:
        run = runs[run_id]
        assert run["status"] == "failed"
        assert "non-finite critic_loss" in run["error"], run["error"]
        assert episodes.get(run_id, []) == []  # stopped at the end of episode 0, the one with the NaN
        assert summary.failed[run_id] == run["error"]
    for run_id in healthy:
        run = runs[run_id]
        assert run["status"] == "finished" and run["error"] is None, run
        assert_contiguous(episodes[run_id])
        assert len(episodes[run_id]) == 2
        assert all(np.isfinite(r[3]) for r in episodes[run_id])
    assert integrity(db) == "ok"
    # a rerun leaves failed runs alone unless asked
    again = run_experiment(experiment, str(db), SweepOptions(workers=1, device="cpu", results_dir=str(tmp_path)))
    assert again.trained == [] and again.skipped_failed == 2 and again.skipped_finished == 2
