"""The CLI end to end on a temporary database, and every bad input's one-line error."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from slackrl import __version__, results
from slackrl.cli import app
from tests.helpers import TINY, assert_figure

runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


def help_of(command: str):
    return runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"}, catch_exceptions=False)


COMMANDS = ("train", "runs", "status", "experiments", "eval", "report", "export", "prune", "delete")


def test_version_and_help():
    assert invoke("--version").output.strip() == f"slackrl {__version__}"
    top = invoke("--help")
    assert top.exit_code == 0 and "--install-completion" in top.output
    for command in COMMANDS:
        assert command in top.output
        sub = help_of(command)
        assert sub.exit_code == 0 and "--db" in sub.output and "SLACKRL_DB" in sub.output
        assert "<bool>" not in sub.output, command  # flags take no value
    train_help = help_of("train").output
    for choices in ("[cpu|cuda|auto]", "[local|ray]", "[sb3|paper]"):
        assert choices in train_help
    report_help = help_of("report").output
    assert "<db folder>/<db name>-<experiment>/report" in report_help and "[episodes|steps]" in report_help
    eval_help = help_of("eval").output
    assert "--test-episodes" in eval_help and "-n" in eval_help and "--episodes" in eval_help  # both spellings shown
    assert "[tanh|squareplus]" in eval_help


def test_shell_completion_script():
    """`--show-completion` prints the script of the shell it is run from, found among its parent processes: here a
    bash that runs it as one command of two (so that bash forks instead of exec'ing it), whatever runs the tests
    (`make test` runs them under /bin/sh, which Typer has no script for)."""
    done = subprocess.run(["bash", "-c", '"$0" -m slackrl.cli --show-completion; exit $?', sys.executable],
                          capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert "complete -o default -F" in done.stdout and "_COMPLETE=complete_bash" in done.stdout


@pytest.mark.slow
def test_train_runs_status_eval_end_to_end(tmp_path):
    db = str(tmp_path / "r" / "s.db")
    result = invoke("train", "--task", "Pendulum-v1", "--method", "sac", "--method", "slack", "--seed", "3",
                    "--steps", "400", "--experiment", "cli", "--db", db, *TINY)
    assert result.exit_code == 0, result.output
    assert "finished 2" in result.output
    frame = results.episodes(db, "cli")
    assert sorted(frame.groupby("method").size().to_dict().items()) == [("sac", 2), ("slack", 2)]
    assert frame["env_step"].max() == 400
    runs = results.runs(db)
    assert list(runs.status) == ["finished", "finished"] and runs.config[0]["train"]["hidden"] == [16]
    assert (tmp_path / "r" / "policies").is_dir()
    # rerunning skips finished runs
    again = invoke("train", "--task", "Pendulum-v1", "--method", "sac", "--method", "slack", "--seed", "3",
                   "--steps", "400", "--experiment", "cli", "--db", db, *TINY)
    assert again.exit_code == 0 and "skipped 2 finished" in again.output
    assert len(results.episodes(db, "cli")) == 4
    listing = runner.invoke(app, ["runs"], env={"SLACKRL_DB": db}, catch_exceptions=False)  # --db from the environment
    assert listing.exit_code == 0 and "Pendulum-v1" in listing.output and "finished" in listing.output
    status = invoke("status", "--db", db)
    assert status.exit_code == 0 and "finished 2" in status.output
    tested = invoke("eval", "--db", db, "--episodes", "2", "--perturb", "--workers", "1")  # the old spelling still works
    assert tested.exit_code == 0, tested.output
    tests = results.tests(db)
    assert len(tests) == 2 * 2 * 2  # runs × kinds × episodes
    assert set(tests.kind) == {"deterministic", "perturbed"}
    assert invoke("eval", "--db", db, "-n", "2", "--perturb").output.startswith("tested 0")
    bad = runner.invoke(app, ["eval", "--db", db, "-n", "0"])  # -n and --episodes are one option: its value is checked
    assert bad.exit_code == 2 and len(bad.output.strip().splitlines()) == 1
    reported = invoke("report", "--db", db, "--experiment", "cli")
    assert reported.exit_code == 0, reported.output
    report_dir = tmp_path / "r" / "s-cli" / "report"  # named after the database, like its policies
    assert (report_dir / "report.html").is_file()
    assert_figure(report_dir / "fig2_returns.png")
    unknown = runner.invoke(app, ["report", "--db", db, "--experiment", "nope"])
    assert unknown.exit_code == 2 and "nope" in unknown.output


def _toml(tmp_path, text: str) -> str:
    path = tmp_path / "exp.toml"
    path.write_text(text)
    return str(path)


GOOD = '[experiments.e]\ntasks = ["Pendulum-v1"]\nmethods = ["sac"]\nseeds = [0]\nsteps = 100\n'


@pytest.mark.parametrize(
    "args, message",
    [
        (["--config", "{bad}"], "malformed TOML"),
        (["--config", "{good}", "--experiment", "f"], "unknown experiment 'f'"),
        (["--config", "{good}", "--experiment", "e", "--set", "gama=0.9"], "unknown key 'gama' (did you mean 'gamma'?)"),
        (["--task", "Pendulm-v1", "--steps", "10"], "unknown task 'Pendulm-v1' (did you mean 'Pendulum-v1', "),
        (["--task", "hopperm"], "unknown task 'hopperm' (did you mean 'HopperM' (Hopper-v4), "),  # before the budget
        (["--task", "Pendulum-v1", "--method", "sak", "--steps", "10"], "unknown method 'sak'"),
        (["--task", "Pendulum-v1", "--steps", "0"], "steps = 0 is out of range"),
        (["--task", "Pendulum-v1"], "needs a budget"),
        (["--task", "Pendulum-v1", "--steps", "10", "--set", "target_entropy=5"], "Δ̄ = -4.307 < 0"),
        (["--task", "Pendulum-v1", "--steps", "10", "--preset", "papr"], "'papr' is not one of 'sb3', 'paper'"),
        (["--task", "Pendulum-v1", "--steps", "10", "--device", "tpu"], "'tpu' is not one of 'cpu', 'cuda', 'auto'"),
        (["--task", "Pendulum-v1", "--steps", "10", "--bogus"], "No such option: --bogus"),
        (["--task", "Pendulum-v1", "--steps", "ten"], "Invalid value for '--steps'"),
        (["--task", "Pendulum-v1", "--steps", "10", "--db", "{file}/sub/x.db"], "cannot create folder"),
    ],
)
def test_bad_input_gives_one_line_error_and_nonzero_exit(tmp_path, args, message):
    bad = tmp_path / "bad.toml"
    bad.write_text("[experiments.e\n")
    good = _toml(tmp_path, GOOD)
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    args = [a.format(bad=bad, good=good, file=a_file) for a in args]
    if "--db" not in args:
        args += ["--db", str(tmp_path / "x.db")]
    result = runner.invoke(app, ["train", *args, "--quiet"])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output


def test_database_problems_are_reported_not_raised(tmp_path):
    missing = runner.invoke(app, ["runs", "--db", str(tmp_path / "none.db")])
    assert missing.exit_code == 2 and "does not exist" in missing.output  # a mistyped path: a usage error
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    foreign = runner.invoke(app, ["runs", "--db", str(junk)])
    assert foreign.exit_code == 1 and "not an SQLite database" in foreign.output  # corrupt: a runtime failure
    train_junk = runner.invoke(app, ["train", "--task", "Pendulum-v1", "--steps", "10", "--db", str(junk), "--quiet"])
    assert train_junk.exit_code == 1 and "not an SQLite database" in train_junk.output
    assert junk.read_bytes() == b"this is not sqlite" * 100  # untouched
    newer = tmp_path / "newer.db"
    conn = sqlite3.connect(newer)
    conn.execute("CREATE TABLE schema_migrations (version INTEGER PRIMARY KEY, name TEXT, applied_at TEXT)")
    conn.execute("INSERT INTO schema_migrations VALUES (99, 'future', 'now')")
    conn.commit()
    conn.close()
    too_new = runner.invoke(app, ["runs", "--db", str(newer)])
    assert too_new.exit_code == 1 and "newer than this slackrl knows" in too_new.output


def test_read_only_database_is_reported_and_left_intact(tmp_path):
    """A database the user cannot write: as root, an immutable file (chattr +i) stands in for a read-only one."""
    import subprocess

    db = tmp_path / "ro.db"
    from slackrl.store import connect

    connect(db).close()
    before = db.read_bytes()
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(db)], capture_output=True).returncode != 0:
            pytest.skip("chattr +i is not supported on this filesystem")
    else:
        db.chmod(0o444)
    try:
        result = runner.invoke(app, ["train", "--task", "Pendulum-v1", "--steps", "10", "--db", str(db), "--quiet"])
        assert result.exit_code == 1, result.output
        assert "read-only" in result.output or "cannot be opened for writing" in result.output, result.output
        assert "Traceback" not in result.output
    finally:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(db)], check=False)
    assert db.read_bytes() == before


def test_missing_checkpoint_fails_that_run_with_a_clear_message(tmp_path):
    import sqlite3

    db = tmp_path / "s.db"
    args = ["train", "--task", "Pendulum-v1", "--method", "sac", "--seed", "0", "--steps", "300", "--db", str(db), *TINY]
    assert runner.invoke(app, args).exit_code == 0
    conn = sqlite3.connect(db)  # pretend the run was interrupted after a checkpoint that has since been deleted
    conn.execute("UPDATE runs SET status = 'interrupted', checkpoint_path = ?, checkpoint_episode = 1",
                 (str(tmp_path / "gone.pt"),))
    conn.commit()
    conn.close()
    episodes_before = len(results.episodes(str(db)))
    result = runner.invoke(app, args)
    assert result.exit_code == 1, result.output
    assert "gone.pt is missing" in result.output
    run = results.runs(str(db)).iloc[0]
    assert run.status == "failed" and "gone.pt is missing" in run.error
    assert len(results.episodes(str(db))) == episodes_before  # nothing stored was lost
    retried = runner.invoke(app, [*args, "--retry-failed"])  # --retry-failed trains it from scratch
    assert retried.exit_code == 0, retried.output
    assert results.runs(str(db)).iloc[0].status == "finished"


def test_eval_without_finished_runs_and_unknown_run(tmp_path):
    db = str(tmp_path / "s.db")
    from slackrl.store import connect

    connect(db).close()
    none = runner.invoke(app, ["eval", "--db", db])
    assert none.exit_code == 1 and "no finished runs" in none.output  # valid usage, nothing to do
    unknown = runner.invoke(app, ["eval", "--db", db, "--run", "42"])
    assert unknown.exit_code == 2 and "unknown run 42" in unknown.output


def test_two_databases_in_one_folder_keep_their_own_policy_files_and_reports(tmp_path):
    dbs = [str(tmp_path / "a.db"), str(tmp_path / "b.db")]
    for db, seed in zip(dbs, ("1", "2")):
        result = invoke("train", "--task", "Pendulum-v1", "--method", "sac", "--seed", seed, "--steps", "200",
                        "--experiment", "two", "--db", db, *TINY)
        assert result.exit_code == 0, result.output
    paths = [results.runs(db).policy_path[0] for db in dbs]  # run 1 of each database
    assert [os.path.basename(p) for p in paths] == ["a-run-1.pt", "b-run-1.pt"]
    assert all(os.path.isfile(p) for p in paths)
    for db in dbs:  # the same experiment name in both: each report goes into its own folder
        assert invoke("report", "--db", db, "--experiment", "two").exit_code == 0
    assert all((tmp_path / f"{name}-two" / "report" / "report.html").is_file() for name in ("a", "b"))


def test_exit_statuses(tmp_path, monkeypatch):
    """2 for usage errors, 1 for runtime failures, 130 after Ctrl-C (the README's table)."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[experiments.e\n")
    db = str(tmp_path / "x.db")
    assert runner.invoke(app, ["train", "--bogus-flag"]).exit_code == 2
    assert runner.invoke(app, ["train", "--config", str(bad), "--db", db, "-q"]).exit_code == 2
    assert runner.invoke(app, ["train", "--task", "NoSuchTask-v9", "--steps", "5", "--db", db, "-q"]).exit_code == 2
    assert runner.invoke(app, ["report", "--db", str(tmp_path / "absent.db")]).exit_code == 2

    import slackrl.sweep.executors as executors
    from slackrl.errors import SlackrlError

    class Unreachable:
        def run(self, jobs, on_records):
            raise SlackrlError("cannot connect to Ray at 10.0.0.1:6379: timed out")

    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: Unreachable())
    import slackrl.sweep.scheduler as scheduler

    monkeypatch.setattr(scheduler, "make_executor", lambda *a, **k: Unreachable())
    args = ["train", "--task", "Pendulum-v1", "--method", "sac", "--steps", "5", "--db", db, *TINY]
    unreachable = runner.invoke(app, args)
    assert unreachable.exit_code == 1 and "cannot connect to Ray" in unreachable.output

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(scheduler, "run_experiment", interrupted)
    assert runner.invoke(app, args).exit_code == 130
