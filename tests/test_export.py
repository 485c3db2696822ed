"""Export round trips: CSV and Parquet read back equal to ``slackrl.results``; TensorBoard event files read back by
TensorBoard's own reader with CleanRL's tags against the env step; the live events of ``train --tensorboard``."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from slackrl import results
from slackrl.cli import app
from slackrl.experiments import Budget, Experiment
from slackrl.records import EpisodeEnded, RunFinished, RunStarted, TaskFacts
from slackrl.store import StoreWriter, connect

runner = CliRunner()


def _episode(method: str, i: int) -> dict:
    return {"episode": i, "env_step": 37 * (i + 1), "episode_return": -100.0 + 3.25 * i + (0.5 if method == "slack" else 0),
            "length": 37, "log_pi": 0.1 * i, "action_norm": 0.4, "alpha": math.exp(-0.1 * i),
            "delta": 0.2 * i if method == "slack" else math.nan, "critic_loss": 1.0 / (i + 1), "actor_loss": -i,
            "alpha_loss": 0.01, "delta_loss": 0.5 if method == "slack" else math.nan, "wall_time": 0.25 * i}


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "e.db"
    conn = connect(path)
    writer = StoreWriter(conn)
    experiment = Experiment("x", ("Pendulum-v1",), ("sac", "slack"), (0,), Budget("steps", 200))
    for row in writer.register(experiment, experiment.runs(), {"Pendulum-v1": TaskFacts(1, "Other")}):
        writer.write([RunStarted(row.run_id),
                      *[EpisodeEnded(row.run_id, **_episode(row.spec.method, i)) for i in range(5)],
                      RunFinished(row.run_id, policy_path=f"p{row.run_id}.pt")])
        writer.add_test_set(row.run_id, "deterministic", 0.0, 0.0, [(10.0 + k, 200, 0.3) for k in range(3)])
    # a test condition of a task that reports episode metrics: its own kind, a metric column
    writer.add_test_set(1, "weight", 0.0, 0.0, [(5.0, 200, 0.2, 1.5), (6.0, 200, 0.25, 2.5)], "",
                        [{"effort": 3.5}, {"effort": 4.0}])
    conn.close()
    return path


def _records(frame: pd.DataFrame) -> list[dict]:
    """Rows as dicts, missing values and empty strings as None (CSV cannot tell None, NaN and '' apart)."""
    rows = frame.astype(object).where(frame.notna(), None).to_dict("records")
    return [{k: None if v == "" else v for k, v in row.items()} for row in rows]


def _expected(db) -> dict[str, pd.DataFrame]:
    frames = {"runs": results.runs(db, "x"), "episodes": results.episodes(db, "x"), "tests": results.tests(db, "x")}
    frames["runs"]["config"] = frames["runs"]["config"].map(lambda c: json.dumps(c, sort_keys=True))
    return frames


def test_csv_round_trip_equals_the_read_api(db, tmp_path):
    result = runner.invoke(app, ["export", "--db", str(db), "-e", "x", "--format", "csv", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    for name, expected in _expected(db).items():
        got = pd.read_csv(tmp_path / f"{name}.csv")
        assert list(got.columns) == list(expected.columns)
        assert _records(got) == _records(expected), name
    runs = pd.read_csv(tmp_path / "runs.csv")
    assert json.loads(runs.config[0])["budget"] == {"unit": "steps", "amount": 200}


def test_parquet_round_trip_equals_the_read_api(db, tmp_path):
    pytest.importorskip("pyarrow")
    result = runner.invoke(app, ["export", "--db", str(db), "-e", "x", "--format", "parquet", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    for name, expected in _expected(db).items():
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / f"{name}.parquet"), expected, check_dtype=False)


def _scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_events_read_back_with_cleanrl_tags_and_steps(db, tmp_path):
    pytest.importorskip("tensorboard")
    result = runner.invoke(app, ["export", "--db", str(db), "-e", "x", "--format", "tensorboard", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Pendulum-v1__sac__0__1", "Pendulum-v1__slack__0__2"]
    episodes = results.episodes(db, "x")
    for folder, method in ((tmp_path / "Pendulum-v1__sac__0__1", "sac"), (tmp_path / "Pendulum-v1__slack__0__2", "slack")):
        scalars = _scalars(folder)
        common = {"charts/episodic_return", "charts/episodic_length", "charts/log_pi", "charts/action_norm",
                  "losses/alpha", "losses/qf_loss", "losses/actor_loss", "losses/alpha_loss", "eval/episodic_return"}
        slack_only = {"losses/delta", "losses/delta_loss"}
        assert set(scalars) == (common | slack_only if method == "slack" else common | {"eval/weight_episodic_return"})
        mine = episodes[episodes.method == method]
        steps, values = zip(*scalars["charts/episodic_return"])
        assert list(steps) == [37, 74, 111, 148, 185] == mine.env_step.tolist()
        np.testing.assert_allclose(values, mine.episode_return, rtol=1e-6)  # stored as float32
        np.testing.assert_allclose([v for _, v in scalars["losses/alpha"]], mine.alpha, rtol=1e-6)
        assert scalars["eval/episodic_return"] == [(0, 10.0), (1, 11.0), (2, 12.0)]
        if method == "sac":
            assert scalars["eval/weight_episodic_return"] == [(0, 5.0), (1, 6.0)]


def test_exporting_twice_keeps_every_curve_once_and_formats_get_their_own_folders(db, tmp_path):
    pytest.importorskip("tensorboard")
    folder = tmp_path / "results"
    copy = folder / "slackrl.db"
    folder.mkdir()
    copy.write_bytes(db.read_bytes())
    for _ in range(2):
        result = runner.invoke(app, ["export", "--db", str(copy), "-e", "x", "--format", "tensorboard"])
        assert result.exit_code == 0, result.output
    logdir = folder / "slackrl-x" / "export" / "tensorboard"
    assert f"to {logdir}" in " ".join(result.output.split())
    run = logdir / "Pendulum-v1__sac__0__1"
    assert len(list(run.glob("events.out.tfevents.*"))) == 1
    assert [s for s, _ in _scalars(run)["charts/episodic_return"]] == [37, 74, 111, 148, 185]  # five episodes, once
    assert runner.invoke(app, ["export", "--db", str(copy), "-e", "x"]).exit_code == 0
    assert sorted(p.name for p in (folder / "slackrl-x" / "export" / "csv").iterdir()) == ["episodes.csv", "runs.csv",
                                                                                           "tests.csv"]
    assert sorted(p.name for p in logdir.iterdir()) == ["Pendulum-v1__sac__0__1", "Pendulum-v1__slack__0__2"]


def test_unknown_experiment_and_format(db, tmp_path):
    unknown = runner.invoke(app, ["export", "--db", str(db), "-e", "nope", "--out", str(tmp_path)])
    assert unknown.exit_code == 2 and "unknown experiment 'nope'" in unknown.output
    bad = runner.invoke(app, ["export", "--db", str(db), "-e", "x", "--format", "xlsx"])
    assert bad.exit_code == 2 and "'xlsx' is not one of" in bad.output


def test_train_tensorboard_writes_the_same_events_live(tmp_path):
    pytest.importorskip("tensorboard")
    db, logdir = tmp_path / "t.db", tmp_path / "tb"
    result = runner.invoke(app, ["train", "--task", "Pendulum-v1", "--method", "slack", "--steps", "400", "--db", str(db),
                                 "--tensorboard", str(logdir), "--set", "hidden=[16]", "--set", "batch_size=16",
                                 "--set", "learning_starts=50", "--quiet", "--workers", "1", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    (folder,) = logdir.iterdir()
    assert folder.name == "Pendulum-v1__slack__0__1"
    live = _scalars(folder)
    episodes = results.episodes(db)
    assert [s for s, _ in live["charts/episodic_return"]] == episodes.env_step.tolist() == [200, 400]
    np.testing.assert_allclose([v for _, v in live["losses/delta"]], episodes.delta, rtol=1e-6)
    exported = tmp_path / "exported"
    assert runner.invoke(app, ["export", "--db", str(db), "--format", "tensorboard", "--out", str(exported)]).exit_code == 0
    assert _scalars(exported / folder.name) == live  # the export writes what the driver wrote live
