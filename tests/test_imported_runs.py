"""A database holding an imported SB3 baseline: every read command works on it, the aggregates compare each pair
of methods on the tasks both have, on the stated scale (0 = untrained, 1 = best run), and the report says nothing
about the seeds or training episodes an imported run never had."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from slackrl.cli import app
from slackrl.report import scale
from slackrl.store import results
from tests.imported import mixed_db

runner = CliRunner()


@pytest.fixture()
def db(tmp_path):
    return str(mixed_db(tmp_path / "mix.db"))


def invoke(*args: str, input: str | None = None):
    result = runner.invoke(app, list(args), input=input)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result


def test_every_read_command_works_with_an_imported_run(db, tmp_path):
    runs = invoke("runs", "--db", db)
    assert runs.exit_code == 0 and "sb3-sac" in runs.output and "5000 steps" in runs.output
    status = invoke("status", "--db", db)
    assert status.exit_code == 0 and "finished 9" in status.output
    assert status.output.count("100%") == 9  # finished (imported included) reads 100 %, not its last episode's share
    experiments = invoke("experiments", "--db", db)
    assert experiments.exit_code == 0 and "mix" in experiments.output
    report = invoke("report", "--db", db, "--out", str(tmp_path / "report"))
    assert report.exit_code == 0 and "open" in report.output
    for fmt in ("csv", "tensorboard"):
        export = invoke("export", "--db", db, "--format", fmt, "--out", str(tmp_path / fmt))
        assert export.exit_code == 0, export.output
    assert "sb3-sac" in pd.read_csv(tmp_path / "csv" / "runs.csv")["method"].tolist()
    prune = invoke("prune", "--db", db)
    assert prune.exit_code == 0 and "would delete" in prune.output
    asked = invoke("delete", "--run", "9", "--db", db, input="n\n")
    assert asked.exit_code == 1 and "about to delete 1 run, 0 configs, 0 files\n" in asked.output
    assert "delete them? [y/N]" in asked.output and "dry run" not in asked.output  # it asks; it is no dry run
    delete = invoke("delete", "--run", "9", "--yes", "--db", db)
    assert delete.exit_code == 0 and "deleted 1 run" in delete.output
    assert 9 not in set(results.runs(db)["run_id"]) and len(results.runs(db)) == 8  # the others untouched


def test_aggregates_are_per_pair_over_the_tasks_both_have(db, tmp_path):
    result = invoke("report", "--db", db, "--out", str(tmp_path))
    assert result.exit_code == 0
    agg = pd.read_csv(tmp_path / "stats_aggregate.csv")
    test = agg[agg.metric == "test_return"].set_index(["pair", "statistic", "method"])
    # slack vs SAC keeps both tasks although sb3-sac has only Pendulum. Pendulum: slack {-130, -120} against
    # SAC {-120, -110}: 0 + 0 + ½ + 0 of 4 pairs = 0.125; Hopper: slack {400, 410} beats SAC {300, 310}: 1
    slack = test.loc[("slack vs sac", "P(X > Y)", "slack > sac")]
    assert (slack.point, slack.n_tasks) == (pytest.approx(0.5625), 2)
    sb3 = test.loc[("sb3-sac vs sac", "P(X > Y)", "sb3-sac > sac")]
    assert (sb3.point, sb3.n_tasks, sb3.tasks) == (0.0, 1, "Pendulum-v1")  # -125 loses to -120 and -110
    # the scale on Pendulum: 0 = the first training episodes' -1200, 1 = the best run's -110 (SAC seed 1)
    iqm = test.loc[("sb3-sac vs sac", "IQM (normalised)", "sb3-sac")]
    assert iqm.point == pytest.approx((-125 + 1200) / 1090)
    sac = test.loc[("sb3-sac vs sac", "IQM (normalised)", "sac")]
    assert sac.point == pytest.approx((-115 + 1200) / 1090)  # IQM of two values: their mean
    assert "final_train_return" not in set(agg[agg.pair == "sb3-sac vs sac"].metric)  # it never trained here
    notes = result.output
    assert "aggregate test return, SB3 SAC (imported) vs SAC: over 1 of 2 tasks (HopperM: not both tested)" in notes
    assert "not registered" not in notes and "recorded no training episode" not in notes


def test_the_scale_keeps_a_tie_a_tie_in_float64_and_float32():
    tied = np.array([-126.5, -127.5])  # the two methods' scores: a tie next to the untrained agent's -1200
    for dtype in (np.float64, np.float32):
        got = scale.TaskRange(-1200.0, -126.5, True).scale(tied.astype(dtype))
        np.testing.assert_allclose(got, [1.0, 1 - 1 / 1073.5], rtol=1e-6)
    drop = scale.TaskRange(-1200.0, -200.0, True).scale(np.array([-100.0], dtype=np.float32), difference=True)
    np.testing.assert_allclose(drop, [-0.1], rtol=1e-6)
    assert np.isnan(scale.TaskRange(5.0, 5.0, True).scale(np.array([5.0]))).all()  # no range: no score


def test_task_ranges_anchor_on_first_episodes_else_the_lowest_score():
    episodes = pd.DataFrame({"run_id": [1, 1, 2, 2, 3], "task": ["A", "A", "A", "A", "A"],
                             "episode": [1, 0, 0, 1, 0], "episode_return": [50.0, -10.0, -30.0, 70.0, -20.0]})
    scores = {"test_return": {"A": {"x": np.array([60.0, 80.0])}, "B": {"y": np.array([3.0, 9.0])}},
              "perturbed_return": {"A": {"x": np.array([90.0])}}}
    ranges = scale.task_ranges(episodes, scores)
    # A: first episodes -10, -30, -20 → median -20; best of every score 90. B: no episodes → its lowest score
    assert ranges["A"] == scale.TaskRange(-20.0, 90.0, True)
    assert ranges["B"] == scale.TaskRange(3.0, 9.0, False)


def test_the_aggregate_figure_labels_its_scale_and_the_imported_method(db, tmp_path):
    from slackrl.report import data as rdata
    from slackrl.report import tables
    from slackrl.report.figure_plan import aggregate_pairs

    data = rdata.load(db, "mix")
    pairs = aggregate_pairs(tables.compute(data, np.random.default_rng(0), reps=50).aggregate)
    assert [p.methods for p in pairs] == [("slack", "sac"), ("sb3-sac", "sac")]
    invoke("report", "--db", db, "--out", str(tmp_path))
    html = (tmp_path / "report.html").read_text(encoding="utf-8")
    assert "SB3 SAC (imported)" in html and "0 = untrained" in html
    assert "Tasks: HopperM = Hopper-v4." in html  # the short name and the gym id, once
