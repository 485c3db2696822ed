"""Which runs a report shows after a smoke override, the experiments listing, prune and delete — through the CLI,
on one small database trained as a new user would (experiments.toml, a --steps override, a rerun)."""

from __future__ import annotations

import re
import shutil
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from slackrl import results
from slackrl.cli import app
from slackrl.report import data as rdata
from slackrl.store.selection import Definition, Selection
from tests.helpers import assert_figure

runner = CliRunner()
TOML = """
[experiments.study]
tasks = ["Pendulum-v1"]
methods = ["sac"]
seeds = [0]
steps = 600
test_episodes = 2

[experiments.study.config]
hidden = [16]
batch_size = 16
learning_starts = 50
"""
FAST = ["--quiet", "--workers", "1", "--device", "cpu"]


def invoke(*args: str):
    result = runner.invoke(app, list(args), catch_exceptions=False)
    return result


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, Path]:
    """run 1: the experiment as configured; run 2: a --steps 200 smoke override; then the original rerun."""
    root = tmp_path_factory.mktemp("selection")
    toml = root / "experiments.toml"
    toml.write_text(TOML)
    db = root / "s.db"
    common = ["--experiment", "study", "--config", str(toml), "--db", str(db), *FAST]
    assert invoke("train", *common).exit_code == 0
    assert invoke("train", *common, "--steps", "200").exit_code == 0
    rerun = invoke("train", *common)
    assert rerun.exit_code == 0 and "skipped 1 finished" in rerun.output
    assert invoke("eval", "--db", str(db), "-n", "2").exit_code == 0
    return db, toml


def _definition(toml: Path) -> Definition:
    from slackrl.experiments import get_experiment

    e = get_experiment(toml, "study")
    return Definition(e.resolved(), e.config_hash, e.run_keys())


def test_the_rerun_makes_the_configured_runs_the_ones_shown_again(study):
    db, toml = study
    runs = results.runs(db, "study").set_index("run_id")
    assert runs.loc[1, "config"]["budget"]["amount"] == 600 and runs.loc[2, "config"]["budget"]["amount"] == 200
    # the read API's latest config is the one most recently trained (a time), not the highest run id
    latest = results.runs(db, "study", latest_only=True)
    assert list(latest.run_id) == [1]
    assert results.episodes(db, "study", latest_only=True).env_step.max() == 600
    # the config history keeps both; the experiment's stored config is the configured one again
    history = results.configs(db, "study")
    assert len(history) == 2 and history.latest.sum() == 1
    assert history.set_index("config_hash").loc[_definition(toml).config_hash, "latest"]
    assert results.experiments(db).set_index("name").loc["study", "config"]["budget"]["amount"] == 600
    # the report (as experiments.toml defines the experiment now) shows run 1 and says what it leaves out
    data = rdata.load(db, "study", Selection(definition=_definition(toml)))
    assert list(data.runs.run_id) == [1] and data.episodes.env_step.max() == 600
    assert data.superseded.startswith("1 run of 1 other config of 'study' not shown")


def test_report_command_notes_superseded_runs_and_shows_the_hash(study, tmp_path):
    db, toml = study
    out = tmp_path / "rep"
    result = invoke("report", "--db", str(db), "--config", str(toml), "-e", "study", "--out", str(out))
    assert result.exit_code == 0, result.output
    notes = [line for line in result.output.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and "1 run of 1 other config of 'study' not shown" in notes[0]
    page = (out / "report.html").read_text(encoding="utf-8")
    digest = _definition(toml).config_hash
    assert f"Config {digest} (as experiments.toml defines it now): 1 run." in page
    assert page.count(f"<td class=\"text\">{digest}</td>") == 1  # the Runs table's config column
    # the x axis follows the steps budget; the curves end at run 1's last step (not the smoke run's 200)
    assert_figure(out / "fig2_returns.png")


def test_config_hash_and_all_configs_choose_otherwise(study, tmp_path):
    db, toml = study
    smoke = results.configs(db, "study").set_index("latest").loc[False, "config_hash"]
    data = rdata.load(db, "study", Selection(config_hash=smoke[:6]))  # a prefix is enough
    assert list(data.runs.run_id) == [2] and data.episodes.env_step.max() == 200
    assert rdata.load(db, "study", Selection(all_configs=True)).runs.run_id.tolist() == [1, 2]
    out = tmp_path / "all"
    result = invoke("report", "--db", str(db), "-e", "study", "--all-configs", "--out", str(out))
    assert result.exit_code == 0 and "note:" not in result.output
    both = runner.invoke(app, ["report", "--db", str(db), "-e", "study", "--all-configs", "--config-hash", smoke])
    assert both.exit_code == 2 and "not both" in both.output
    unknown = runner.invoke(app, ["report", "--db", str(db), "-e", "study", "--config-hash", "ffff"])
    assert unknown.exit_code == 2 and "no such config" in unknown.output


def test_experiments_lists_file_and_database_with_counts(study):
    db, toml = study
    result = runner.invoke(app, ["experiments", "--db", str(db), "--config", str(toml)], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    row = next(line for line in result.output.splitlines() if "│ study" in line)
    cells = [c.strip() for c in row.strip("│ ").split("│")]
    assert cells[:9] == ["study", "yes", "2", _definition(toml).config_hash, "1", "1", "0", "0", "1"]


def _copy(study, tmp_path) -> tuple[Path, Path]:
    db, toml = study
    target = tmp_path / "copy"
    shutil.copytree(db.parent, target, ignore=shutil.ignore_patterns("rep", "all"))
    copied = target / db.name
    conn = sqlite3.connect(copied)  # the copy's runs name the copy's files
    conn.execute("UPDATE runs SET policy_path = replace(policy_path, ?, ?)", (str(db.parent), str(target)))
    conn.commit()
    conn.close()
    return copied, target / toml.name


def _listed(output: str) -> tuple[set[int], set[str]]:
    runs = {int(m) for m in re.findall(r"^  run (\d+) ", output, flags=re.M)}
    files = set(re.findall(r"^  file (\S+) ", output, flags=re.M))
    return runs, files


def test_prune_dry_run_changes_nothing_and_yes_removes_exactly_what_it_listed(study, tmp_path):
    db, toml = _copy(study, tmp_path)
    policies = db.parent / "policies"
    orphan = policies / "s-run-99.pt"
    orphan.write_bytes(b"left by a deleted run")
    other_db_file = policies / "other-run-1.pt"  # another database's file in the same folder: never touched
    other_db_file.write_bytes(b"x")
    conn = sqlite3.connect(db)  # a third run that failed, of the current config's experiment
    conn.execute("INSERT INTO runs (experiment, task, method, seed, config_hash, config, package_version, status,"
                 " created_at, error) SELECT experiment, task, method, 5, 'f00', config, package_version, 'failed',"
                 " created_at, 'boom' FROM runs WHERE run_id = 1")
    conn.commit()
    conn.close()
    before = {name: getattr(results, name)(db) for name in ("runs", "episodes", "tests", "configs")}
    files_before = sorted(p.name for p in policies.iterdir())
    dry = invoke("prune", "--db", str(db), "--config", str(toml))
    assert dry.exit_code == 0 and "would delete 2 runs, 1 config, 2 files" in dry.output, dry.output
    for name, frame in before.items():  # a dry run changes nothing
        assert getattr(results, name)(db).equals(frame), name
    assert sorted(p.name for p in policies.iterdir()) == files_before
    listed_runs, listed_files = _listed(dry.output)
    assert listed_runs == {2, 3} and {Path(f).name for f in listed_files} == {"s-run-2.pt", "s-run-99.pt"}

    done = invoke("prune", "--db", str(db), "--config", str(toml), "--yes")
    assert done.exit_code == 0 and "deleted 2 runs, 1 config, 2 files" in done.output
    assert _listed(done.output) == (listed_runs, listed_files)  # what it did is what the dry run listed
    assert results.runs(db).run_id.tolist() == [1]
    assert set(results.episodes(db).run_id) == {1} and set(results.tests(db).run_id) == {1}
    assert len(results.configs(db)) == 1
    assert sorted(p.name for p in policies.iterdir()) == ["other-run-1.pt", "s-run-1.pt"]
    assert "would delete 0 runs, 0 configs, 0 files" in invoke("prune", "--db", str(db), "--config", str(toml)).output


def test_prune_keeps_an_experiment_whose_current_definition_is_untrained(study, tmp_path):
    db, toml = _copy(study, tmp_path)
    toml.write_text(TOML.replace("steps = 600", "steps = 700"))
    dry = invoke("prune", "--db", str(db), "--config", str(toml))
    assert "would delete 0 runs" in dry.output and "none of its configs pruned (train it first)" in dry.output


def test_delete_run(study, tmp_path):
    db, _ = _copy(study, tmp_path)
    policy = Path(results.runs(db).set_index("run_id").loc[2, "policy_path"])
    assert policy.is_file()
    asked = runner.invoke(app, ["delete", "--run", "2", "--db", str(db)], input="n\n")
    assert asked.exit_code == 1 and "nothing deleted" in asked.output and len(results.runs(db)) == 2
    result = invoke("delete", "--run", "2", "--db", str(db), "--yes")
    assert result.exit_code == 0 and "deleted 1 run, 0 configs, 1 file" in result.output
    assert results.runs(db).run_id.tolist() == [1] and not policy.exists()
    assert set(results.episodes(db).run_id) == {1}
    unknown = runner.invoke(app, ["delete", "--run", "42", "--db", str(db), "--yes"])
    assert unknown.exit_code == 2 and "unknown run 42" in unknown.output
