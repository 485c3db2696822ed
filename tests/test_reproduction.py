"""REPRODUCTION.md from a synthetic paper-tiny database: every claim measured, each kind of verdict, the figures
copied and linked, and the timing of the full studies from the measured throughput."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from slackrl.experiments import Budget, Experiment
from slackrl.records import EpisodeEnded, RunFinished, RunStarted, TaskFacts
from slackrl.report import data as rdata
from slackrl.report import reproduction, tables
from slackrl.store import StoreWriter, connect
from tests.helpers import assert_figure

REPO = Path(__file__).resolve().parents[1]
TASKS = ("Hopper-v4", "HopperBulletEnv-v0")
FACTS = {"Hopper-v4": TaskFacts(3, "MuJoCo"), "HopperBulletEnv-v0": TaskFacts(3, "PyBullet")}
EPISODES, STEPS_PER_EPISODE = 40, 50


def _make_db(path: Path) -> Path:
    """paper-tiny-shaped: SAC's ln π at |A| = 3, slack's lower and noisier; slack's action norm smaller on HopperM
    only; equal deterministic returns; perturbation costs SAC ~20 and slack ~5; spreads across seeds a bit larger
    for SAC. Training took one hour of wall clock (set below)."""
    rng = np.random.default_rng(0)
    conn = connect(path)
    writer = StoreWriter(conn)
    experiment = Experiment("paper-tiny", TASKS, ("sac", "slack"), (0, 1, 2), Budget("steps", EPISODES * STEPS_PER_EPISODE),
                            preset="paper", test_episodes=4, description="synthetic paper-tiny")
    for row in writer.register(experiment, experiment.runs(), FACTS):
        task, method, seed = row.spec.task, row.spec.method, row.spec.seed
        slack = method == "slack"
        records = [RunStarted(row.run_id)]
        for ep in range(EPISODES):
            log_pi = (0.5 + 1.5 * rng.standard_normal()) if slack else 3.0 + 0.05 * rng.standard_normal()
            records.append(EpisodeEnded(
                row.run_id, episode=ep, env_step=(ep + 1) * STEPS_PER_EPISODE, episode_return=10.0 * ep, length=50,
                log_pi=log_pi, action_norm=0.5, alpha=0.1, delta=1.0 if slack else None, critic_loss=1.0,
                actor_loss=1.0, alpha_loss=0.1, delta_loss=0.1 if slack else None, wall_time=float(ep)))
        records.append(RunFinished(row.run_id, policy_path=f"/tmp/p{row.run_id}.pt"))
        writer.write(records)
        norm = (0.4 if slack else 0.6) if task == "Hopper-v4" else (0.7 if slack else 0.6)
        ret = 200.0 + (7.0 if slack else 10.0) * (seed - 1) + 0.1 * rng.standard_normal()
        drop = (5.0 if slack else 20.0) + 0.5 * rng.standard_normal()
        det = [(ret, 50, norm, 1.0 if slack else 3.0)] * 4
        writer.add_test_set(row.run_id, "deterministic", 0.0, 0.0, det)
        writer.add_test_set(row.run_id, "perturbed", row.spec.perturb_p, 0.2, [(ret - drop, 50, norm, 2.0)] * 4,
                            "squareplus")
    conn.execute("UPDATE runs SET started_at = '2026-01-01T00:00:00+00:00', finished_at = '2026-01-01T01:00:00+00:00'")
    conn.execute("UPDATE test_sets SET created_at = CASE WHEN test_set_id = 1 THEN '2026-01-01T01:00:00+00:00'"
                 " ELSE '2026-01-01T01:06:00+00:00' END")
    conn.close()
    return path


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    db = _make_db(root / "paper-tiny.db")
    out = reproduction.write_reproduction(db, "paper-tiny", root / "REPRODUCTION.md", root / "docs",
                                          config=REPO / "experiments.toml", cores=2, reps=200)
    return root, out.read_text(encoding="utf-8"), db


def _row(text: str, key: str) -> str:
    return next(line for line in text.splitlines() if line.startswith(f"| ({key}) |"))


def test_each_claim_gets_a_row_with_its_verdict(page):
    _, text, _ = page
    assert "**holds**" in _row(text, "a") and "HopperM: 3" in _row(text, "a") and "−H* = \\|A\\|" in _row(text, "a")
    assert "**holds**" in _row(text, "b")
    assert "**does not hold**" in _row(text, "c")  # slack's norm is larger on HopperB
    assert "**holds**" in _row(text, "d") and "comparable" in _row(text, "d")
    assert "**holds**" in _row(text, "e")
    assert "**not shown at this budget**" in _row(text, "f")  # smaller sd, but 3 seeds cannot show it
    assert "P(slack's drop > SAC's) = 1" in text
    assert ("Measured: 2 tasks (HopperM, HopperB); 3 seeds of SAC, 3 seeds of Slack (proposal); 2,000 steps per run;"
            " preset paper; 4 test episodes per test set.") in text


def test_claims_use_the_reports_numbers(page):
    _, _, db = page
    data = rdata.load(db, "paper-tiny")
    claims = {c.key: c for c in reproduction.measure_claims(data, tables.compute(data, np.random.default_rng(0), reps=50))}
    hopper = claims["c"].rows[0]
    assert hopper.task == "HopperM" and hopper.direction and "slack 0.4 vs SAC 0.6" in hopper.text
    assert claims["c"].rows[1].direction is False
    scores = rdata.run_test_scores(data.tests, "deterministic")
    hop = scores[scores.task == "Hopper-v4"]
    sd = {m: hop.loc[hop.method == m, "score"].std(ddof=1) for m in ("sac", "slack")}
    assert sd["sac"] == pytest.approx(10.0, rel=0.05) and sd["slack"] == pytest.approx(7.0, rel=0.05)  # as built
    assert claims["f"].rows[0].p == pytest.approx(scipy.stats.f.sf(sd["sac"] ** 2 / sd["slack"] ** 2, 2, 2))


def test_figures_are_copied_and_linked(page):
    root, text, _ = page
    for name in reproduction.REPORT_FIGURES:
        assert_figure(root / "docs" / f"reproduction-{name}.png")
        assert f"](docs/reproduction-{name}.png)" in text


def test_timing_of_the_full_studies_from_the_measured_throughput(page):
    _, text, _ = page
    steps = 12 * EPISODES * STEPS_PER_EPISODE  # 24 000 member env steps in one hour on 2 cores
    assert f"{steps:,} member env steps" in text and "6.7 member env steps per second, 3.33 per core" in text
    assert "the tests took 6 min more" in text
    small = 6 * 2 * 4 * 100_000 / (steps / 3600)  # paper-small: 4.8M steps
    assert f"| paper-small | 4,800,000 | {small / 86400:.1f} days |" in text
    paper_bound = 6 * 2 * 12 * 2000 * 1000
    assert f"| paper | ≤ {paper_bound:,} |" in text
    assert "| 47 min |" in text  # 512 cores: 4.8M / (3.33 × 512) s


def test_missing_experiment_is_a_one_line_error(page, tmp_path):
    _, _, db = page
    assert reproduction.main(["--db", str(db), "--experiment", "paper-huge", "--out", str(tmp_path / "R.md"),
                              "--docs", str(tmp_path / "d"), "--config", str(REPO / "experiments.toml")]) == 2
    assert not (tmp_path / "R.md").exists()


def test_the_robot_study_block_is_kept_when_the_page_is_regenerated(page, tmp_path):
    """benchmarks/impedance.py writes its Table I between markers; make reproduce rewrites the rest and keeps it."""
    target = tmp_path / "REPRODUCTION.md"
    reproduction.write_kept_block(target, "## Robot\n\nfirst table")
    assert target.read_text().startswith("# Does slackrl reproduce the paper?")
    reproduction.write_kept_block(target, "## Robot\n\nsecond table")  # replaces, does not add
    text = target.read_text()
    assert "second table" in text and "first table" not in text and text.count(reproduction.KEPT_BEGIN) == 1
    _, _, db = page
    reproduction.write_reproduction(db, "paper-tiny", target, tmp_path / "docs", config=REPO / "experiments.toml",
                                    cores=2, reps=200)
    text = target.read_text()
    assert "| (a) |" in text and "has not been run" not in text  # the claims replaced the placeholder head
    assert text.count("second table") == 1 and text.index("| (a) |") < text.index(reproduction.KEPT_BEGIN)
    assert reproduction.kept_block(tmp_path / "absent.md") == ""
