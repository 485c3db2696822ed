"""REPRODUCTION.md from a synthetic paper-tiny database: every claim measured and judged on one scale, the scale's
pieces by hand (equivalence test, permutation test of the worst seeds, fluctuation around the trend, the floor
effect), the figures copied and linked, the data shipped and the claims recomputed from it alone (for the committed
page too), and the timing of the full studies from the measured throughput."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from typer.testing import CliRunner

from slackrl.cli import app
from slackrl.experiments import Budget, Experiment
from slackrl.records import EpisodeEnded, RunFinished, RunStarted, TaskFacts
from slackrl.report import claims as rclaims
from slackrl.report import data as rdata
from slackrl.report import reproduction
from slackrl.report.claims import Verdict
from slackrl.store import StoreWriter, connect
from tests.helpers import assert_figure

REPO = Path(__file__).resolve().parents[1]
TASKS = ("Hopper-v4", "HopperBulletEnv-v0")
FACTS = {"Hopper-v4": TaskFacts(3, "MuJoCo"), "HopperBulletEnv-v0": TaskFacts(3, "PyBullet")}
EPISODES, STEPS_PER_EPISODE = 40, 50


def _make_db(path: Path) -> Path:
    """paper-tiny-shaped: SAC's ln π at |A| = 3, slack's lower and noisier; slack's action norm smaller on HopperM
    only; deterministic returns equal but for slack's +1; perturbation costs SAC ~20 and slack ~5; spreads across
    seeds a bit larger for SAC; equal training returns. Training took one hour of wall clock (set below)."""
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
                log_pi=log_pi, action_norm=0.5, alpha=0.1, delta=1.0 if slack else math.nan, critic_loss=1.0,
                actor_loss=1.0, alpha_loss=0.1, delta_loss=0.1 if slack else math.nan, wall_time=float(ep),
                nu_optimizer=1.0 + 0.01 * ep, nu_target=1.0 + 0.02 * ep))
        records.append(RunFinished(row.run_id, policy_path=f"/tmp/p{row.run_id}.pt"))
        writer.write(records)
        norm = (0.4 if slack else 0.6) if task == "Hopper-v4" else (0.7 if slack else 0.6)
        ret = 200.0 + (7.0 * (seed - 1) + 1.0 if slack else 10.0 * (seed - 1)) + 0.1 * rng.standard_normal()
        drop = (5.0 if slack else 20.0) + 0.5 * rng.standard_normal()
        det = [(ret, 50, norm, 1.0 if slack else 3.0, None, 0.5 if slack else 3.0)] * 4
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


def _overall(text: str, key: str) -> str:
    return _row(text, key).rstrip(" |").rsplit("|", 1)[-1].strip()


def test_each_claim_gets_a_row_judged_on_one_scale(page):
    _, text, _ = page
    expected = {
        "a": "**holds**",  # SAC's ln π 3 ± 0.05 against 3 ± 0.3: the equivalence test is significant on both tasks
        "b1": "**holds**", "b2": "**holds**",  # slack's ln π 0.5 ± 1.5 against 3 ± 0.05
        "c": "**no sign**",  # smaller on HopperM, larger on HopperB; constant per method, so no test
        "d": "**direction only**",  # slack +1 over SAC against seed spreads of 7 and 10
        "d2": "**direction only**",  # worst seeds 194 against 190; 3 seeds cannot reach p < 0.05
        "e2": "**holds**",  # drops 5 ± 0.5 against 20 ± 0.5
        "f": "**direction only**",  # sd 7 against 10 (F-test p ≈ 0.3)
        "g": "**no sign**",  # equal training returns: not higher on HopperM (the claimed side)
    }
    for key, verdict in expected.items():
        assert _overall(text, key) == verdict, (key, _row(text, key))
    assert "against −H* = 3 ± 0.3 (mean; range" in _row(text, "a") and "*holds*" in _row(text, "a")
    assert "HopperB:" in _row(text, "c") and "*no sign*" in _row(text, "c") and "*direction only*" in _row(text, "c")
    assert "Overall: " in text and "of 10 claims." in text
    assert ("Measured: 2 tasks (HopperM, HopperB); 3 seeds of SAC, 3 seeds of Slack (proposal); 2,000 steps per run;"
            " preset paper; 4 test episodes per test set.") in text
    assert "HopperM: 0.1% of the paper's 2000 episodes × 1000 steps, final training returns SAC 375–375" in text
    assert "## Where slackrl corrects the paper" in text and "binds at ln π = −H* = +|A|" in text


def test_claims_use_the_per_run_scores(page):
    _, _, db = page
    data = rdata.load(db, "paper-tiny")
    claims = {c.key: c for c in rclaims.measure_claims(data)}
    hopper = claims["c"].rows[0]
    assert hopper.task == "HopperM" and hopper.verdict is Verdict.DIRECTION_ONLY and "slack 0.4 vs SAC 0.6" in hopper.text
    assert claims["c"].rows[1].verdict is Verdict.NO_SIGN
    scores = rdata.run_test_scores(data.tests, "deterministic")
    hop = scores[scores.task == "Hopper-v4"]
    sd = {m: hop.loc[hop.method == m, "score"].std(ddof=1) for m in ("sac", "slack")}
    assert sd["sac"] == pytest.approx(10.0, rel=0.05) and sd["slack"] == pytest.approx(7.0, rel=0.05)  # as built
    assert claims["f"].rows[0].p == pytest.approx(scipy.stats.f.sf(sd["sac"] ** 2 / sd["slack"] ** 2, 2, 2))
    x, y = (hop.loc[hop.method == m, "score"] for m in ("slack", "sac"))
    assert claims["d"].rows[0].p == pytest.approx(scipy.stats.ttest_ind(x, y, equal_var=False).pvalue)


@pytest.mark.parametrize("direction, p, verdict", [
    (True, 0.01, Verdict.HOLDS), (True, 0.2, Verdict.DIRECTION_ONLY), (False, 0.2, Verdict.NO_SIGN),
    (False, 0.01, Verdict.CONTRADICTED), (True, math.nan, Verdict.DIRECTION_ONLY), (None, 0.01, Verdict.NO_DATA)])
def test_the_scale(direction, p, verdict):
    assert rclaims.judge(direction, p) is verdict


def test_a_claims_overall_verdict_is_its_weakest_tasks():
    rows = [rclaims.TaskResult("A", "", Verdict.HOLDS), rclaims.TaskResult("B", "", Verdict.DIRECTION_ONLY),
            rclaims.TaskResult("C", "", Verdict.NOT_SCORED)]
    assert rclaims.Claim("x", "", rows).verdict is Verdict.DIRECTION_ONLY
    assert rclaims.Claim("x", "", rows[:1] + [rclaims.TaskResult("D", "", Verdict.CONTRADICTED)]).verdict \
        is Verdict.CONTRADICTED
    assert rclaims.Claim("x", "", rows[2:]).verdict is Verdict.NOT_SCORED
    assert rclaims.Claim("x", "", []).verdict is Verdict.NO_DATA


def test_equivalence_test_by_hand():
    """x = (2.9, 3, 3.1) against 3 ± 0.3: t = 0.3/(0.1/√3) = 5.196 on 2 degrees of freedom, whose tail is
    ½(1 − t/√(t² + 2)) = 0.01754 (Student's t with 2 df in closed form)."""
    inside, p = rclaims.within_band(np.array([2.9, 3.0, 3.1]), 3.0, 0.3)
    t = 0.3 / (0.1 / math.sqrt(3))
    assert inside and p == pytest.approx(0.5 * (1 - t / math.sqrt(t * t + 2)), rel=1e-9)
    assert p == pytest.approx(0.01754, abs=1e-5)
    outside, p_out = rclaims.within_band(np.array([3.9, 4.0, 4.1]), 3.0, 0.3)  # 0.7 above the band's top
    t = 0.7 / (0.1 / math.sqrt(3))
    assert not outside and p_out == pytest.approx(0.5 * (1 - t / math.sqrt(t * t + 2)), rel=1e-9)


def test_worst_seed_permutation_by_hand():
    """Of the 20 ways to split six scores into two groups of three, only the observed one puts 5, 6, 7 together:
    one-sided 1/20, two-sided 0.1."""
    assert rclaims.minimum_gap_p(np.array([5.0, 6.0, 7.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(0.1)
    # x's worst 2 against y's worst 1: splits with gap ≥ 1 are those where 1 is not in x: C(5,3)/20 = 1/2, doubled
    assert rclaims.minimum_gap_p(np.array([2.0, 6.0, 7.0]), np.array([1.0, 5.0, 8.0])) == pytest.approx(1.0)


def test_fluctuation_leaves_the_trend_out():
    ramp = np.linspace(0.0, 10.0, 50)
    assert rclaims.residual_sd(ramp) == pytest.approx(0.0, abs=1e-12)  # a drift is no fluctuation
    assert np.std(ramp[25:], ddof=1) > 1.0  # which the sd over the second half counted
    noise = np.random.default_rng(0).standard_normal(4000)
    assert rclaims.residual_sd(noise + ramp.mean()) == pytest.approx(1.0, rel=0.1)


def _one_task_data(slack: list[float], sac: list[float]) -> rdata.ReportData:
    rows = [{"run_id": i, "task": "Hopper-v4", "method": m, "seed": i, "kind": "deterministic", "p": 0.0,
             "amplitude": 0.0, "episode": 0, "episode_return": r, "test_set_id": i, "variant": ""}
            for i, (m, r) in enumerate([("slack", r) for r in slack] + [("sac", r) for r in sac])]
    tests = pd.DataFrame(rows)
    runs = tests[["run_id", "task", "method", "seed"]].assign(status="finished", config=[{}] * len(rows), variant="",
                                                               error="", act_dim=3, simulator="MuJoCo")
    return rdata.assemble("x", "", {"tasks": ["Hopper-v4"], "methods": ["sac", "slack"]}, runs,
                          pd.DataFrame(columns=["run_id", "episode", "env_step"]), tests)


def test_a_method_whose_runs_all_failed_is_not_scored_for_its_spread():
    data = _one_task_data(slack=[10.0, 12.0, 11.0], sac=[15.0, 900.0, 1500.0])  # slack's runs all at the floor
    row = rclaims.slack_test_return_varies_less(data).rows[0]
    assert row.verdict is Verdict.NOT_SCORED and "every run of slack failed" in row.text and "floor effect" in row.text
    spread = rclaims.slack_test_return_varies_less(_one_task_data(slack=[800.0, 1000.0, 1200.0], sac=[15.0, 900.0, 1500.0])).rows[0]
    assert spread.verdict in rclaims.SCALE


def test_figures_are_copied_and_linked(page):
    root, text, _ = page
    for name in ("fig2_returns", "fig3_log_pi", "fig4_test_returns", "fig5_action_norm", "fig6_perturbed_returns",
                 "extra_nu_optimizer", "extra_nu_target"):
        assert_figure(root / "docs" / f"reproduction-{name}.png")
        assert f"](docs/reproduction-{name}.png)" in text


def test_the_data_ships_and_the_claims_recompute_from_it_alone(page, tmp_path):
    root, text, db = page
    shipped = root / "docs" / "reproduction"
    assert sorted(p.name for p in shipped.iterdir()) == ["episodes.csv", "experiment.json", "runs.csv", "tests.csv"]
    assert "policy_path" not in (shipped / "runs.csv").read_text().splitlines()[0]
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    for path in shipped.iterdir():  # the files alone, away from the database
        (moved / path.name).write_bytes(path.read_bytes())
    recomputed = reproduction.claims_from_shipped_data(moved)
    assert recomputed == reproduction.claims_section(rdata.load(db, "paper-tiny"))
    assert "\n".join(recomputed) in text


def test_the_committed_page_recomputes_from_its_shipped_data():
    """REPRODUCTION.md's claims table equals the one computed from docs/reproduction/ alone."""
    shipped = REPO / "docs" / "reproduction"
    page = (REPO / "REPRODUCTION.md").read_text(encoding="utf-8")
    if not shipped.is_dir():
        assert reproduction.CLAIMS_BEGIN not in page, "the page claims shipped data that is not there"
        pytest.skip("REPRODUCTION.md predates the shipped data: `make reproduce` writes both")
    assert "\n".join(reproduction.claims_from_shipped_data(shipped)) in page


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


def test_reproduce_command_errors_are_one_line(page, tmp_path):
    _, _, db = page
    runner = CliRunner()
    result = runner.invoke(app, ["reproduce", "--db", str(db), "--experiment", "paper-huge", "--out",
                                 str(tmp_path / "R.md"), "--docs", str(tmp_path / "d"), "--config",
                                 str(REPO / "experiments.toml")])
    assert result.exit_code == 2 and "unknown experiment 'paper-huge'" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "R.md").exists()
    missing = runner.invoke(app, ["reproduce", "--db", str(tmp_path / "none.db"), "--out", str(tmp_path / "R.md")])
    assert missing.exit_code != 0 and len(missing.output.strip().splitlines()) == 1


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
