"""Tests of another episode count or perturbation are another test set: the report shows one protocol per task and
kind (the experiment's by default, `--tests N` to choose), names it, and names what it leaves out."""

from __future__ import annotations

import pandas as pd
import pytest
from typer.testing import CliRunner

from slackrl.cli import app
from slackrl.errors import ConfigError
from slackrl.report.protocols import Protocol, choose_protocols
from slackrl.store import StoreWriter, connect
from tests.imported import mixed_db

runner = CliRunner()


@pytest.fixture()
def db(tmp_path):
    """The mixed database plus a quick `eval -n 2` on Pendulum's trained runs (returns 500 above the 4-episode
    ones) and one perturbed set of another p."""
    path = mixed_db(tmp_path / "p.db")
    conn = connect(path)
    writer = StoreWriter(conn)
    for run_id, det in ((1, -120.0), (2, -110.0), (3, -130.0), (4, -120.0)):
        writer.add_test_set(run_id, "deterministic", 0.0, 0.0, [(det + 500, 200, 0.5)] * 2)
    writer.add_test_set(1, "perturbed", 0.5, 0.2, [(0.0, 200, 0.5)] * 4, "tanh")
    conn.close()
    return str(path)


def per_task(folder, metric="test_return", task="Pendulum-v1"):
    frame = pd.read_csv(folder / "stats_per_task.csv")
    return frame[(frame.metric == metric) & (frame.task == task)].set_index("method")


def test_the_report_shows_the_configured_protocol_and_names_the_rest(db, tmp_path):
    result = runner.invoke(app, ["report", "--db", db, "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "tests shown: deterministic: 4 episodes · perturbed: 4 episodes, p = 0.2, amplitude 0.2, tanh" \
           " (Pendulum-v1); 4 episodes, p = 0.05, amplitude 0.2, tanh (HopperM)" in result.output
    assert ("note: Pendulum-v1 deterministic tests of 2 episodes (4 runs) left out: the report shows 4 episodes"
            " (`--tests 2` shows those)") in result.output
    assert "note: Pendulum-v1 perturbed tests of 4 episodes, p = 0.5, amplitude 0.2, tanh (1 run) left out" in result.output
    # the medians are those of the 4-episode sets: SAC seeds -120 and -110, slack -130 and -120
    assert per_task(tmp_path).loc["sac", "median"] == -115 and per_task(tmp_path).loc["slack", "median"] == -125
    # each run's perturbation drop pairs its own 4-episode sets: -100 on Pendulum for every run
    assert (per_task(tmp_path, "perturbation_drop").loc[["sac", "slack"], "median"] == -100).all()
    html = (tmp_path / "report.html").read_text(encoding="utf-8")
    assert "Tests shown: deterministic: 4 episodes" in html and "Test protocol: 4 episodes." in html


def test_tests_chooses_another_episode_count(db, tmp_path):
    result = runner.invoke(app, ["report", "--db", db, "--out", str(tmp_path), "--tests", "2"])
    assert result.exit_code == 0, result.output
    assert "tests shown: deterministic: 2 episodes" in result.output
    assert "note: HopperM deterministic tests: none of 2 episodes (stored: 4 episodes)" in result.output
    assert per_task(tmp_path).loc["sac", "median"] == 385  # (-120 + 500 + -110 + 500) / 2
    bad = runner.invoke(app, ["report", "--db", db, "--out", str(tmp_path), "--tests", "0"])
    assert bad.exit_code == 2 and "--tests 0: expected a positive number of test episodes" in bad.output


def sets(rows):
    """A tests frame of one episode row per given (set id, run, task, kind, p, episodes) test set."""
    out = []
    for set_id, run, task, kind, p, n in rows:
        out += [{"test_set_id": set_id, "run_id": run, "task": task, "kind": kind, "p": p, "amplitude": 0.2 if p else 0.0,
                 "perturb_squash": "tanh" if p else "", "episode": i, "episode_return": float(set_id)} for i in range(n)]
    return pd.DataFrame(out)


def test_without_the_configured_count_the_count_most_runs_have_wins():
    tests = sets([(1, 1, "T", "deterministic", 0.0, 3), (2, 2, "T", "deterministic", 0.0, 3),
                  (3, 1, "T", "deterministic", 0.0, 5), (4, 1, "T", "deterministic", 0.0, 3)])
    chosen = choose_protocols(tests, configured=10)
    assert chosen.protocols == [Protocol("T", "deterministic", 3, 0.0, 0.0, "")]
    assert sorted(set(chosen.tests["test_set_id"])) == [2, 4]  # run 1's newest 3-episode set, run 2's only one
    with pytest.raises(ConfigError):
        choose_protocols(tests, configured=10, asked=True)
