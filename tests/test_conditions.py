"""Named test conditions end to end: experiments.toml's test_conditions, the one-line error for an unknown one,
`slackrl eval` storing each condition as its own test kind with the task's metrics and a 'fixed' baseline run per
seed, the read API's metric columns, and Table I (values and bold by hand)."""

from __future__ import annotations

import dataclasses
import json
import math
import sqlite3

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch

from slackrl import results
from slackrl.algo.nets import Actor
from slackrl.algo.squash import make_squash
from slackrl.config import build_config
from slackrl.errors import ConfigError
from slackrl.evaluation.driver import run_eval
from slackrl.evaluation.episodes import episode_seed, evaluate_policy
from slackrl.experiments import Budget, Experiment, TaskSettings, load_experiments
from slackrl.records import RunFinished, RunStarted
from slackrl.report import build_report
from slackrl.report import condition_table as table1
from slackrl.store import StoreWriter, connect
from slackrl.store.prune import plan_prune
from slackrl.store.selection import Definition, Selection, choose
from slackrl.sweep.scheduler import validate_experiment
from slackrl.train.envs import task_conditions, task_info, task_revision
from slackrl.train.policy import load_policy, policy_blob
from slackrl.train.tensorfile import tensor_bytes

SHORT = "ShortImpedance-v0"
"""The variable-impedance task with 30-step episodes, so that tests test in seconds."""
if SHORT not in gym.envs.registry:
    gym.register(SHORT, entry_point="slackrl.tasks.impedance:VariableImpedanceEnv", kwargs={"episode_steps": 30},
                 max_episode_steps=30)
CONDITIONS = ("fixed", "vanilla", "weight", "interaction")


def _experiment(conditions=CONDITIONS) -> Experiment:
    """The impedance task's study, its revision looked up as `slackrl train` does."""
    experiment = Experiment("cond", (SHORT,), ("sac", "slack"), (0, 1), Budget("steps", 100), test_episodes=2,
                            per_task={SHORT: TaskSettings(test_conditions=tuple(conditions))})
    return experiment.with_task_facts(task_revision, task_conditions)


@pytest.fixture(scope="module")
def tested_db(tmp_path_factory):
    """Four finished runs with untrained policies (a seeded random actor each), then `slackrl eval`."""
    root = tmp_path_factory.mktemp("conditions")
    db = str(root / "c.db")
    experiment = _experiment()
    facts = validate_experiment(experiment)
    conn = connect(db)
    writer = StoreWriter(conn)
    rows = writer.register(experiment, experiment.runs(), facts)
    config = build_config("sb3", {"hidden": [8]})
    info = task_info(SHORT)
    for row in rows:
        actor = Actor(1, info.obs_dim, info.act_dim, config.hidden, config.norm, make_squash(config.squash))
        actor.reset_parameters([torch.Generator().manual_seed(row.run_id)])
        policy = tensor_bytes(policy_blob(actor.state_dict(), config, SHORT, info.obs_dim, info.act_dim,
                                          info.action_low, info.action_high))
        writer.write([RunStarted(row.run_id), RunFinished(row.run_id, policy=policy)])
    conn.close()
    summary = run_eval(db, "cond", workers=1)
    assert summary.errors == {}
    return db, summary


def test_experiments_toml_lists_conditions_per_task(tmp_path):
    path = tmp_path / "e.toml"
    path.write_text('[experiments.x]\ntasks = ["ImpedanceM"]\nmethods = ["sac"]\nseeds = [0]\nsteps = 10\n'
                    '[experiments.x.task.ImpedanceM]\ntest_conditions = ["fixed", "weight"]\n')
    spec = load_experiments(path)["x"].runs()[0]
    assert spec.task == "VariableImpedance-v0" and spec.test_conditions == ("fixed", "weight")
    assert spec.resolved()["test"]["conditions"] == ["fixed", "weight"]
    without = Experiment("x", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10)).runs()[0]
    assert "conditions" not in without.resolved()["test"]  # tasks without conditions keep their run identity
    unlisted = Experiment("x", ("VariableImpedance-v0",), ("sac",), (0,), Budget("steps", 10))
    unlisted = unlisted.with_task_facts(task_revision, task_conditions).runs()[0]  # as the scheduler and CLI stamp it
    assert unlisted.test_conditions == ("fixed", "vanilla", "weight", "interaction")  # the task's own, Table I's
    path.write_text(path.read_text().replace('["fixed", "weight"]', '"weight"'))
    with pytest.raises(ConfigError, match="expected a list of test condition names"):
        load_experiments(path)


def test_an_unknown_condition_is_one_line_naming_the_allowed_ones():
    with pytest.raises(ConfigError) as error:
        validate_experiment(_experiment(("vanila",)))
    message = str(error.value)
    assert "unknown test condition 'vanila' (did you mean 'vanilla'?)" in message
    assert "allowed: fixed, vanilla, weight, interaction" in message and "\n" not in message
    pendulum = Experiment("p", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 10),
                          per_task={"Pendulum-v1": TaskSettings(test_conditions=("weight",))})
    with pytest.raises(ConfigError, match="allowed: none"):
        validate_experiment(pendulum)


def test_the_cli_answers_an_unknown_condition_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from slackrl.cli import app

    path = tmp_path / "e.toml"
    path.write_text('[experiments.x]\ntasks = ["ImpedanceM"]\nmethods = ["sac"]\nseeds = [0]\nsteps = 10\n'
                    '[experiments.x.task.ImpedanceM]\ntest_conditions = ["wieght"]\n')
    result = CliRunner().invoke(app, ["train", "-c", str(path), "-e", "x", "--db", str(tmp_path / "x.db"), "--quiet"])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error:"), result.output
    assert "'wieght'" in lines[0] and "allowed: fixed, vanilla, weight, interaction" in lines[0]
    assert not (tmp_path / "x.db").exists()  # nothing was written


def test_eval_stores_each_condition_as_its_own_kind_with_the_metrics(tested_db):
    db, summary = tested_db
    runs = results.runs(db, "cond")
    fixed = runs[runs.method == "fixed"]
    assert sorted(fixed.seed) == [0, 1] and set(fixed.status) == {"finished"} and fixed.policy_path.isna().all()
    policy_ids = set(runs.run_id[runs.method != "fixed"])
    assert sorted(k for r, k in summary.tested if r in policy_ids) == sorted(
        ["deterministic", "vanilla", "weight", "interaction"] * 4)
    assert sorted(k for r, k in summary.tested if r not in policy_ids) == ["vanilla", "vanilla"]
    tests = results.tests(db, "cond")
    for column in ("tracking_error", "exceedance", "effort", "action_norm", "log_pi"):
        assert column in tests.columns
    sizes = tests.groupby(["method", "kind"]).size().to_dict()
    assert sizes == {("fixed", "vanilla"): 4, ("sac", "deterministic"): 4, ("sac", "vanilla"): 4,
                     ("sac", "weight"): 4, ("sac", "interaction"): 8,  # one episode per scripted pattern
                     ("slack", "deterministic"): 4, ("slack", "vanilla"): 4, ("slack", "weight"): 4,
                     ("slack", "interaction"): 8}
    baseline = tests[tests.method == "fixed"]
    assert baseline.log_pi.isna().all() and (baseline.action_norm == 0).all()
    trained = tests[tests.method != "fixed"]
    assert trained[["tracking_error", "exceedance", "effort", "log_pi"]].notna().all().all()
    assert ((tests.exceedance >= 0) & (tests.exceedance <= 100)).all()
    again = run_eval(db, "cond", workers=1)
    assert again.tested == [] and again.skipped == 18


def test_the_baselines_belong_to_the_config_they_are_compared_in(tested_db):
    """Whatever shows the trained runs shows their baselines: the experiment as defined now, its latest config,
    that config by hash; and a prune keeps them."""
    db, _ = tested_db
    experiment = _experiment()
    definition = Definition(experiment.resolved(), experiment.config_hash, experiment.run_keys())
    runs = results.runs(db, "cond")
    fixed = set(runs.run_id[runs.method == "fixed"])
    assert len(fixed) == 2
    chosen = choose(db, "cond", runs, Selection(definition=definition), {})
    assert chosen.run_ids == set(runs.run_id) and chosen.superseded is None
    assert fixed <= set(results.runs(db, "cond", latest_only=True).run_id)
    assert fixed <= set(results.runs(db, "cond", config_hash=experiment.config_hash).run_id)
    assert plan_prune(db, {"cond": definition}).runs == []


def test_the_task_revision_is_part_of_a_runs_identity(tested_db, tmp_path):
    """The impedance task's revision (2: sensor noise in the impedance loop) is in its runs' and baselines' configs, a
    task without one keeps the configs it always had, and a finished run of revision 0 does not pass for a current one."""
    db, _ = tested_db
    runs = results.runs(db, "cond")
    assert {r["task_revision"] for r in runs.config} == {2}  # the trained runs and the 'fixed' baselines alike
    plain = Experiment("plain", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 100))
    assert "task_revision" not in plain.runs()[0].resolved()

    experiment = _experiment()
    old_db = str(tmp_path / "old.db")
    conn = connect(old_db)
    writer = StoreWriter(conn)
    before = [dataclasses.replace(spec, task_revision=0) for spec in experiment.runs()]  # as revision 0 stored them
    old_rows = writer.register(experiment, before, validate_experiment(experiment))
    for row in old_rows:
        writer.write([RunStarted(row.run_id), RunFinished(row.run_id, policy_path="p.pt")])
    rows = writer.register(experiment, experiment.runs())
    conn.close()
    assert {r.status for r in rows} == {"pending"}  # trained anew, not adopted
    assert not {r.run_id for r in rows} & {r.run_id for r in old_rows}
    assert set(results.runs(old_db, "cond").status) == {"finished", "pending"}  # the old runs stay stored


def test_a_baseline_is_not_shown_without_its_trained_runs(tested_db):
    """experiments.toml now defines a longer budget: no trained run is of it yet, and the baselines (whose identity
    has no budget) are neither shown alone nor make a prune take the trained runs for superseded."""
    db, _ = tested_db
    longer = Experiment("cond", (SHORT,), ("sac", "slack"), (0, 1), Budget("steps", 200), test_episodes=2,
                        per_task={SHORT: TaskSettings(test_conditions=CONDITIONS)})
    longer = longer.with_task_facts(task_revision, task_conditions)
    definition = Definition(longer.resolved(), longer.config_hash, longer.run_keys())
    fixed = results.runs(db, "cond").query("method == 'fixed'")
    assert {("fixed", int(s), h) for s, h in zip(fixed.seed, fixed.config_hash)} <= {k[1:] for k in longer.run_keys()}
    assert choose(db, "cond", results.runs(db, "cond"), Selection(definition=definition), {}).run_ids == set()
    plan = plan_prune(db, {"cond": definition})
    assert plan.runs == [] and "none of its configs pruned" in plan.notes[0]


def test_stored_condition_tests_reproduce_and_share_trajectories(tested_db):
    db, _ = tested_db
    run = results.runs(db, "cond").iloc[0]
    weight = results.tests(db, "cond")
    weight = weight[(weight.run_id == run.run_id) & (weight.kind == "weight")]
    fresh = evaluate_policy(load_policy(run.policy_path), int(run.seed), 2, "weight", env_kwargs={"payload_mass": 0.5})
    np.testing.assert_allclose(weight.episode_return, [r.episode_return for r in fresh])
    np.testing.assert_allclose(weight.effort, [r.metrics["effort"] for r in fresh])
    # every condition starts its episode i from the same seed (the same trajectory), apart from the standard tests
    assert episode_seed(3, 1, "vanilla") == episode_seed(3, 1, "weight") != episode_seed(3, 1, "deterministic")
    training_seeds = set(range(100))  # runs train from their small integer seeds onwards
    assert not {episode_seed(s, i, "vanilla") for s in range(12) for i in range(100)} & training_seeds


def test_traces_keep_one_episode_of_each_condition(tested_db):
    db, _ = tested_db
    traces = results.traces(db, "cond")
    assert set(traces.episode) == {0}
    assert set(traces.name) == {"tracking_error", "k_p_x", "k_p_y", "k_p_z", "k_d_x", "k_d_y", "k_d_z"}
    assert traces.groupby(["test_set_id", "name"]).size().eq(30).all()
    fixed = traces[(traces.method == "fixed") & traces.name.str.startswith("k_")]
    assert set(fixed.value) == {50.0, 5.0}  # the baseline holds the initial impedance


def test_eval_refuses_a_stored_condition_the_task_does_not_declare(tested_db, tmp_path):
    import shutil

    db = str(tmp_path / "copy.db")
    shutil.copy(tested_db[0], db)
    conn = sqlite3.connect(db)
    (config,) = conn.execute("SELECT config FROM runs WHERE run_id = 1").fetchone()
    config = json.loads(config)
    config["test"]["conditions"] = ["vanilla", "bogus"]
    conn.execute("UPDATE runs SET config = ? WHERE run_id = 1", (json.dumps(config),))
    conn.commit()
    conn.close()
    before = len(results.tests(db))
    with pytest.raises(ConfigError, match="unknown test condition 'bogus'.*allowed: fixed, vanilla, weight"):
        run_eval(db, "cond", workers=1, run_id=1)
    assert len(results.tests(db)) == before


def test_the_report_renders_table_1_and_the_episode_figure(tested_db, tmp_path):
    db, _ = tested_db
    result = build_report(db, "cond", out_dir=tmp_path / "report", reps=50)
    names = {p.name for p in result.paths}
    assert {"table1.csv", "table1.md", "fig_test_episode.png"} <= names
    frame = pd.read_csv(tmp_path / "report" / "table1.csv")
    assert list(zip(frame.test, frame.method)) == [("vanilla", "fixed"), ("vanilla", "sac"), ("vanilla", "slack"),
                                                   ("weight", "sac"), ("weight", "slack"),
                                                   ("interaction", "sac"), ("interaction", "slack")]
    assert list(frame.n) == [4, 4, 4, 4, 4, 8, 8]
    page = result.html.read_text()
    assert "Table I: test conditions" in page and "<strong>" in page
    assert not any("fixed" in note for note in result.missing)  # a baseline trains nothing and misses nothing


def _tests(rows: list[tuple]) -> pd.DataFrame:
    """Test episodes as results.tests() returns them: (method, kind, seed, return, error, exceedance, effort, norm,
    log_pi) per row; test sets numbered in the order the kinds first appear."""
    frame = pd.DataFrame(rows, columns=["method", "kind", "seed", "episode_return", "tracking_error", "exceedance",
                                        "effort", "action_norm", "log_pi"])
    frame["task"] = "VariableImpedance-v0"
    frame["test_set_id"] = frame["kind"].map({"vanilla": 1, "weight": 2, "deterministic": 3})
    return frame


def test_table_1_is_mean_and_sd_over_seeds_and_episodes_with_the_best_in_bold():
    nan = math.nan
    frame = table1.table(_tests([
        ("fixed", "vanilla", 0, -1.0, 0.04, 6.0, 3.0, 0.0, nan),
        ("fixed", "vanilla", 1, 3.0, 0.02, 2.0, 3.5, 0.0, nan),
        ("sac", "vanilla", 0, 10.0, 0.03, 1.0, 3.6, 1.8, 6.0),
        ("sac", "vanilla", 1, 20.0, 0.03, 3.0, 3.8, 1.6, 7.0),
        ("slack", "vanilla", 0, 30.0, 0.02, 0.0, 3.4, 1.5, 2.0),
        ("slack", "vanilla", 1, 40.0, 0.03, 2.0, 3.6, 1.5, 3.0),
        ("slack", "vanilla", 1, 50.0, 0.025, 1.0, 3.5, 1.5, 4.0),
        ("sac", "weight", 0, 5.0, 0.01, 0.0, 4.0, 1.0, 1.0),
        ("slack", "weight", 0, 4.0, 0.02, 0.0, 4.5, 2.0, 2.0),
        ("sac", "deterministic", 0, 99.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # not a condition: not in Table I
    ]))
    assert list(zip(frame.test, frame.method)) == [("vanilla", "fixed"), ("vanilla", "sac"), ("vanilla", "slack"),
                                                   ("weight", "sac"), ("weight", "slack")]
    fixed, sac, slack, w_sac, w_slack = (frame.iloc[i] for i in range(5))
    assert (fixed.episode_return_mean, fixed.episode_return_sd) == pytest.approx((1.0, math.sqrt(8)))
    assert (slack.episode_return_mean, slack.episode_return_sd) == pytest.approx((40.0, 10.0))
    assert (sac.exceedance_mean, sac.exceedance_sd) == pytest.approx((2.0, math.sqrt(2)))
    assert math.isnan(fixed.action_norm_mean) and math.isnan(fixed.log_pi_mean)  # N/A without a policy
    assert [slack.episode_return_best, sac.episode_return_best, fixed.episode_return_best] == [True, False, False]
    assert fixed.effort_best and not slack.effort_best  # mean efforts 3.25 < 3.5 < 3.7
    assert slack.tracking_error_best and slack.exceedance_best and slack.log_pi_best and slack.action_norm_best
    assert math.isnan(w_sac.exceedance_sd) and w_sac.exceedance_best and w_slack.exceedance_best  # a tie: both
    markdown = table1.markdown(frame)
    assert "| Vanilla | Slack (proposal) | 3 | **40.00 (10.00)** |" in markdown
    assert "| Vanilla | Fixed | 2 | 1.00 (2.83) | 0.030 (0.014) | 4.00 (2.83) | **3.25 (0.35)** | N/A | N/A |" in markdown
    assert "<strong>40.00 (10.00)</strong>" in table1.html_table(frame)
