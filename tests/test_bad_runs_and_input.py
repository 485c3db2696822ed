"""No bad run and no bad text takes a command down: each case gives its exit status and one line, and what was stored
before stays."""

from __future__ import annotations

import datetime as dt
import math
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from slackrl.cli import app
from slackrl.config import build_config, parse_set_option
from slackrl.errors import ConfigError, SlackrlError
from slackrl.evaluation.driver import unusable_as_failed
from slackrl.experiments import Budget, Experiment, parse_experiment
from slackrl.files import artifacts
from slackrl.records import EpisodeEnded, RunFailed, RunFinished, RunStarted, TaskFacts, TestFailed, TestSetDone
from slackrl.store import StoreWriter, connect, open_existing, results
from slackrl.store.db import read_only_uri
from slackrl.store.prune import plan_delete
from slackrl.sweep.scheduler import SweepOptions, run_experiment
from slackrl.train.sb3_import import read_sb3_model
from slackrl.train.tensorfile import load_tensors, save_tensors
from tests.helpers import GATED_TASK, Trainer, assert_figure, sb3_zip, torch_bytes, wait_for, write_config

runner = CliRunner()
TINY = {"hidden": [16], "batch_size": 16, "learning_starts": 50, "checkpoint_every": 0}
TINY_SET = ["--set", "hidden=[16]", "--set", "batch_size=16", "--set", "learning_starts=50"]
PENDULUM = {"Pendulum-v1": TaskFacts(1, "Other")}


def one_line(result) -> str:
    """The error line of a CLI result (stderr and stdout together), checked to be one line."""
    text = result.output.strip()
    assert "\n" not in text and "Traceback" not in text, text
    return text


def runs_of(db: Path) -> dict[int, tuple]:
    with sqlite3.connect(db) as conn:
        return {r[0]: r[1:] for r in conn.execute("SELECT run_id, status, owner, error FROM runs")}


# ----------------------------------------------------------------------------- eval of an unusable policy
def test_a_policy_with_nan_weights_fails_its_own_run_and_the_others_are_tested(tmp_path, one_torch_thread):
    experiment = Experiment("nan", ("Pendulum-v1",), ("sac",), (0, 1), Budget("episodes", 1), overrides=TINY,
                            test_episodes=2)
    db = tmp_path / "nan.db"
    summary = run_experiment(experiment, str(db), SweepOptions(workers=1, device="cpu", results_dir=str(tmp_path)))
    assert sorted(summary.finished) == [1, 2]
    bad = artifacts.policy_path(tmp_path, "", 1)
    blob = load_tensors(bad, "policy file")
    name = next(k for k, v in blob["actor"].items() if v.is_floating_point())
    blob["actor"][name] = torch.full_like(blob["actor"][name], math.nan)
    save_tensors(blob, bad)

    result = runner.invoke(app, ["eval", "--db", str(db), "-w", "1"])
    assert result.exit_code == 1, result.output
    assert f"run 1: policy file {bad} has non-finite weights" in " ".join(result.output.split())
    tests = results.tests(db)
    assert set(tests["run_id"]) == {2} and len(tests) == 2 and tests["episode_return"].notna().all()
    rerun = runner.invoke(app, ["eval", "--db", str(db), "-w", "1"])  # the same line again; run 2 is not retested
    assert rerun.exit_code == 1 and "skipped 1 already done" in rerun.output


def test_a_test_set_with_a_non_finite_return_becomes_that_runs_failure():
    rows = [(-120.5, 200, 0.3), (math.inf, 200, 0.3)]
    record = TestSetDone(4, kind="perturbed", p=0.05, amplitude=0.2, rows=rows)
    failed = unusable_as_failed(record, "/r/policies/run-4.pt")
    assert isinstance(failed, TestFailed) and failed.run_id == 4
    assert failed.error == ("policy file /r/policies/run-4.pt: test episode 1 of its perturbed test returned"
                                       " inf: not stored")
    fine = TestSetDone(5, kind="deterministic", p=0.0, amplitude=0.0, rows=rows[:1])
    assert unusable_as_failed(fine, "p.pt") is fine


# ----------------------------------------------------------------------------- train's summary and exit status
def test_a_run_whose_policy_could_not_be_written_is_reported_failed(tmp_path, one_torch_thread):
    (tmp_path / "policies").write_text("a file where the policies folder should be")
    db = tmp_path / "lost.db"
    result = runner.invoke(app, ["train", "-q", "-t", "Pendulum-v1", "-m", "sac", "--episodes", "1", "-w", "1",
                                 "--device", "cpu", "--db", str(db), *TINY_SET, "--set", "checkpoint_every=0"])
    text = " ".join(result.output.split())
    assert result.exit_code == 1, text
    assert "finished 0 · failed 1" in text and "policy could not be written" in text
    ((status, owner, error),) = runs_of(db).values()
    assert status == "failed" and owner is None and "policy could not be written" in error


# ----------------------------------------------------------------------------- runs, status, experiments
def registered(db: Path, name: str = "e", errors: tuple = ("diverged: non-finite critic_loss", None)) -> None:
    conn = connect(db)
    writer = StoreWriter(conn)
    experiment = Experiment(name, ("Pendulum-v1",), ("sac",), tuple(range(len(errors))), Budget("episodes", 3))
    for row, error in zip(writer.register(experiment, experiment.runs(), PENDULUM), errors):
        if error:
            writer.write([RunStarted(row.run_id), RunFailed(row.run_id, error=error)])
    conn.close()


def test_runs_shows_a_run_with_an_error_beside_one_without(tmp_path):
    db = tmp_path / "r.db"
    registered(db)
    result = runner.invoke(app, ["runs", "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert "diverged: non-finite critic_loss" in result.output and "pending" in result.output


@pytest.mark.parametrize("name", ["[/]", "[link=https://x.invalid]e[/link]", "[bold]x"])
def test_names_print_as_written_never_as_markup(tmp_path, name):
    db = tmp_path / "r.db"
    registered(db, name, errors=("boom",))
    for command in ("runs", "status"):
        result = runner.invoke(app, [command, "--db", str(db)])
        assert result.exit_code == 0, result.output
        assert name in result.output
    bad = runner.invoke(app, ["train", "-t", name, "--episodes", "1", "--db", str(db)])
    assert bad.exit_code == 2 and name in one_line(bad)


def test_the_experiments_table_prints_a_markup_name_as_written(tmp_path):
    db = tmp_path / "r.db"
    registered(db, "[/]")
    config = tmp_path / "x.toml"
    config.write_text('[experiments."[/]"]\ntasks = ["Pendulum-v1"]\nmethods = ["sac"]\nseeds = [0]\nepisodes = 3\n')
    result = runner.invoke(app, ["experiments", "--config", str(config), "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert "[/]" in result.output


def test_a_method_name_in_mathtext_renders_as_plain_text_in_the_report(tmp_path):
    db = tmp_path / "m.db"
    conn = connect(db)
    writer = StoreWriter(conn)
    experiment = Experiment("m", ("Pendulum-v1",), ("sac", "slack"), (0,), Budget("episodes", 4), test_episodes=2)
    for row in writer.register(experiment, experiment.runs(), PENDULUM):
        episodes = [EpisodeEnded(row.run_id, episode=i, env_step=50 * (i + 1), episode_return=-100.0 + i, length=50,
                                 wall_time=0.1 * i) for i in range(4)]
        writer.write([RunStarted(row.run_id), *episodes, RunFinished(row.run_id, policy_path=f"p{row.run_id}.pt")])
        writer.add_test_set(row.run_id, "deterministic", 0.0, 0.0, [(-90.0 - row.run_id, 50, 0.4), (-95.0, 50, 0.5)])
    conn.execute("UPDATE runs SET method = ? WHERE method = 'slack'", (r"$\frac{$",))
    conn.close()
    result = runner.invoke(app, ["report", "--db", str(db), "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert_figure(tmp_path / "out" / "fig2_returns.png")
    assert r"$\frac{$" in (tmp_path / "out" / "report.html").read_text()


# ----------------------------------------------------------------------------- runs left running
@pytest.mark.parametrize("flag, value", [("group_size", 0), ("group_size", -1), ("workers", 0), ("workers", -1)])
def test_group_size_and_workers_are_checked_before_any_run_is_claimed(tmp_path, flag, value):
    db = tmp_path / "g.db"
    registered(db, errors=(None,))
    experiment = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 3))
    options = SweepOptions(device="cpu", results_dir=str(tmp_path), **{flag: value})
    with pytest.raises(ConfigError, match=f"--{flag.replace('_', '-')} {value}: expected a positive integer"):
        run_experiment(experiment, str(db), options)
    assert runs_of(db) == {1: ("pending", None, None)}
    result = runner.invoke(app, ["train", "-e", "e", "--db", str(db), f"--{flag.replace('_', '-')}", str(value),
                                 "-t", "Pendulum-v1", "-m", "sac", "--episodes", "3"])
    assert result.exit_code == 2 and "expected a positive integer" in one_line(result)


def stamp(ago: dt.timedelta) -> str:
    return (dt.datetime.now(dt.timezone.utc) - ago).isoformat(timespec="seconds")


def test_a_run_whose_driver_is_gone_is_not_running(tmp_path):
    db = tmp_path / "s.db"
    registered(db, errors=(None, None))
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE runs SET status = 'running', owner = 'elsewhere.invalid:7', heartbeat_at = ? WHERE"
                     " run_id = 1", (stamp(dt.timedelta(hours=1)),))
        conn.execute("UPDATE runs SET status = 'running', owner = 'elsewhere.invalid:8', heartbeat_at = ? WHERE"
                     " run_id = 2", (stamp(dt.timedelta(seconds=30)),))
    assert dict(zip(results.runs(db)["run_id"], results.runs(db)["status"])) == {1: "interrupted", 2: "running"}
    assert [r.run_id for r in plan_delete(db, [1]).runs] == [1]
    with pytest.raises(ConfigError, match="run 2 is running"):
        plan_delete(db, [2])


@pytest.mark.slow
def test_sigterm_marks_the_runs_interrupted_and_exits_143(tmp_path):
    """SIGTERM to the driver, as `timeout`, Slurm's scancel and its time limit send it, while its run is held at a
    known step."""
    config = write_config(tmp_path / "exp.toml", "term", [GATED_TASK], ["sac"], [0], 4, 1)
    db = tmp_path / "term.db"
    gate = tmp_path / "gate"
    trainer = Trainer(tmp_path, ["-e", "term", "--config", str(config), "--db", str(db), "-w", "1"],
                      {"SLACKRL_TEST_GATE": str(gate), "SLACKRL_TEST_GATE_STEP": "260"})
    try:
        wait_for(lambda: Path(f"{gate}.waiting").exists(), "the run to reach the gate", trainer.proc, log=trainer.log)
        trainer.proc.send_signal(signal.SIGTERM)
        assert trainer.wait(120) == 143, trainer.output()
        assert "interrupted" in trainer.output()
        ((status, owner, _),) = runs_of(db).values()
        assert status == "interrupted" and owner is None
        with sqlite3.connect(db) as conn:
            assert conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0] >= 1  # the first episode is kept
    finally:
        trainer.cleanup()


# ----------------------------------------------------------------------------- bad input
def test_more_runs_than_the_limit_are_refused_in_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("SLACKRL_MAX_RUNS", "5")
    experiment = Experiment("big", ("Pendulum-v1",), ("sac", "slack"), (0, 1, 2), Budget("episodes", 3))
    with pytest.raises(ConfigError) as exc:
        experiment.runs()
    assert str(exc.value) == ("experiment 'big' expands into 6 runs, more than the limit of 5: set SLACKRL_MAX_RUNS=N"
                              " to raise it")
    config = tmp_path / "big.toml"
    config.write_text("[experiments.big]\ntasks = [\"Pendulum-v1\"]\nmethods = [\"sac\", \"slack\"]\n"
                      f"seeds = {list(range(3))}\nepisodes = 3\n")
    result = runner.invoke(app, ["experiments", "--config", str(config), "--db", str(tmp_path / "none.db")])
    assert result.exit_code == 2 and "more than the limit of 5" in one_line(result)
    monkeypatch.setenv("SLACKRL_MAX_RUNS", "6")
    assert len(experiment.runs()) == 6


def test_runs_register_in_bulk_each_with_its_own_row(tmp_path):
    experiment = Experiment("bulk", ("Pendulum-v1",), ("sac", "slack"), tuple(range(100)), Budget("episodes", 3))
    conn = connect(tmp_path / "b.db")
    writer = StoreWriter(conn)
    rows = writer.register(experiment, experiment.runs(), PENDULUM)
    stored = {(m, s): i for i, m, s in conn.execute("SELECT run_id, method, seed FROM runs")}
    assert len(rows) == len(stored) == 200
    assert all(stored[(r.spec.method, r.spec.seed)] == r.run_id and r.status == "pending" for r in rows)
    again = writer.register(experiment, experiment.runs(), PENDULUM)  # idempotent: the same rows
    assert [r.run_id for r in again] == [r.run_id for r in rows]
    (links,) = conn.execute("SELECT COUNT(*) FROM experiment_config_runs").fetchone()
    assert links == 200
    conn.close()


@pytest.mark.parametrize("field", ["init_alpha", "log_std_max", "epsilon_scale", "gamma", "lr"])
@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
def test_every_float_field_must_be_finite(field, value):
    key, parsed = parse_set_option(f"{field}={value}")
    with pytest.raises(ConfigError) as exc:
        build_config("sb3", {key: parsed})
    assert f"{field} = " in str(exc.value) and "\n" not in str(exc.value)


def test_an_infinite_field_on_the_command_line_is_refused(tmp_path):
    result = runner.invoke(app, ["train", "-t", "Pendulum-v1", "--episodes", "1", "--set", "init_alpha=inf",
                                 "--db", str(tmp_path / "x.db")])
    assert result.exit_code == 2 and "init_alpha = inf is out of range: expected a finite number" in one_line(result)
    assert not (tmp_path / "x.db").exists()


def test_a_seed_past_64_bits_is_one_line(tmp_path):
    result = runner.invoke(app, ["train", "-t", "Pendulum-v1", "--episodes", "1", "--seed", str(2**63),
                                 "--db", str(tmp_path / "x.db")])
    assert result.exit_code == 2 and f"--seed {2**63}: expected integers from 0 to 2**63 - 1" in one_line(result)
    table = {"tasks": ["Pendulum-v1"], "methods": ["sac"], "seeds": [2**63 - 1, 2**64], "episodes": 3}
    with pytest.raises(ConfigError, match=f"seeds {2**64}: expected integers from 0 to 2"):
        parse_experiment("e", table)
    table["seeds"] = [2**63 - 1]
    assert parse_experiment("e", table).seeds == (2**63 - 1,)


def test_another_applications_database_is_refused_and_left_unchanged(tmp_path):
    foreign = tmp_path / "notes.db"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE notes (id INTEGER PRIMARY KEY, text TEXT)")
        conn.execute("INSERT INTO notes (text) VALUES ('mine')")
    conn.close()
    before = foreign.read_bytes()
    result = runner.invoke(app, ["train", "-t", "Pendulum-v1", "--episodes", "1", "--db", str(foreign)])
    assert result.exit_code == 2 and "is not a slackrl database" in one_line(result)
    assert foreign.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.db"]  # no -wal, no policies/, nothing added
    with pytest.raises(SlackrlError, match="not a slackrl database"):
        open_existing(foreign)


@pytest.mark.parametrize("name", ["run#1.db", "a?b.db", "100%.db"])
def test_a_database_name_with_uri_characters_is_read_as_named(tmp_path, name):
    db = tmp_path / name
    registered(db, errors=(None,))
    result = runner.invoke(app, ["runs", "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(name)) == []  # no stray files
    assert read_only_uri(str(db)).startswith("file:" + str(tmp_path).replace("%", "%25"))


def read_only_mount(source: Path, target: Path) -> bool:
    """Bind ``source`` read-only at ``target`` (needs root and a kernel that lets this process mount)."""
    if os.geteuid() != 0:
        return False
    target.mkdir()
    ok = subprocess.run(["mount", "--bind", str(source), str(target)], capture_output=True).returncode == 0
    if ok and subprocess.run(["mount", "-o", "remount,ro,bind", str(target)], capture_output=True).returncode == 0:
        return True
    if ok:
        subprocess.run(["umount", str(target)], capture_output=True)
    return False


def test_a_database_on_a_read_only_filesystem_can_be_read(tmp_path):
    source = tmp_path / "src"
    source.mkdir()
    registered(source / "r.db")
    mounted = tmp_path / "ro"
    if not read_only_mount(source, mounted):
        pytest.skip("cannot make a read-only mount here (needs root)")
    try:
        result = runner.invoke(app, ["runs", "--db", str(mounted / "r.db")])
        assert result.exit_code == 0, result.output
        assert "diverged" in result.output
        assert "&immutable=1" in read_only_uri(str(mounted / "r.db"))
    finally:
        subprocess.run(["umount", str(mounted)], capture_output=True)


def test_deeply_nested_sb3_data_is_one_line(tmp_path):
    depth = sys.getrecursionlimit() * 20
    path = sb3_zip(tmp_path / "deep.zip", {"data": b'{"a": ' + b"[" * depth + b"]" * depth + b"}",
                                           "policy.pth": torch_bytes({"actor.mu.weight": torch.zeros(1, 1)})})
    with pytest.raises(SlackrlError) as exc:
        read_sb3_model(path)
    assert str(exc.value) == f"data of SB3 model {path} is nested too deeply to be a Stable-Baselines3 model's"
