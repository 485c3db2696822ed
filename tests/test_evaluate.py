"""Policy tests: perturbation statistics, bounds and squash, ln π of the executed actions by hand, reproducibility,
rows per test set."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from slackrl import results
from slackrl.errors import ConfigError
from slackrl.evaluation.driver import run_eval
from slackrl.evaluation.episodes import episode_seed, evaluate_policy, perturb, policy_act, run_episode
from slackrl.evaluation.wrappers import PerturbAction, noise_map
from slackrl.experiments import Budget, Experiment
from slackrl.sweep.scheduler import SweepOptions, run_experiment
from slackrl.train.policy import load_policy
from tests.helpers import assert_drawn, gif_frames


def test_perturbation_replaces_at_rate_p_and_stays_within_the_amplitude():
    rng = np.random.default_rng(0)
    action = np.full(3, 0.9)
    n, p, amplitude = 20_000, 0.2, 0.2
    replaced = []
    for _ in range(n):
        out, was = perturb(action, rng, p, amplitude)
        replaced.append(was)
        if was:
            assert np.all(np.abs(out) <= amplitude)
        else:
            assert out is action
    rate = np.mean(replaced)
    assert abs(rate - p) < 4 * np.sqrt(p * (1 - p) / n)  # within 4 standard errors
    none_out, none_was = perturb(action, rng, 0.0, amplitude)
    assert not none_was and none_out is action


def test_squareplus_perturbation_is_amplitude_times_n_over_root_n2_plus_b():
    action, b = np.zeros(4), 2.0
    out, was = perturb(action, np.random.default_rng(3), 1.0, 0.2, noise_map("squareplus", b))
    rng = np.random.default_rng(3)
    rng.random()  # the replacement draw
    n = rng.standard_normal(4)
    assert was and np.allclose(out, 0.2 * n / np.sqrt(n * n + b)) and np.all(np.abs(out) < 0.2)
    tanh_out, _ = perturb(action, np.random.default_rng(3), 1.0, 0.2)
    assert np.allclose(tanh_out, 0.2 * np.tanh(n)) and not np.allclose(tanh_out, out)


@pytest.fixture(scope="module")
def trained_db(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    db = str(root / "s.db")
    experiment = Experiment("ev", ("Pendulum-v1",), ("sac", "slack"), (0,), Budget("steps", 300),
                            overrides={"hidden": [16], "batch_size": 16, "learning_starts": 50}, test_episodes=3)
    summary = run_experiment(experiment, db, SweepOptions(workers=1, device="cpu", results_dir=str(root)))
    assert len(summary.finished) == 2
    return db


def test_deterministic_tests_reproduce_and_match_n(trained_db):
    policy_path = results.runs(trained_db).policy_path[0]
    policy = load_policy(policy_path)
    first = evaluate_policy(policy, 0, 4, "deterministic")
    second = evaluate_policy(load_policy(policy_path), 0, 4, "deterministic")
    assert len(first) == 4 and first == second
    assert len({r[0] for r in first}) > 1  # different test episodes start from different states
    perturbed = evaluate_policy(policy, 0, 4, "perturbed", 0.5, 0.2)
    assert perturbed == evaluate_policy(policy, 0, 4, "perturbed", 0.5, 0.2)
    assert perturbed != evaluate_policy(policy, 0, 4, "perturbed", 0.0, 0.2)
    # every (run seed, episode, kind) gets its own environment seed
    seeds = [episode_seed(run, episode, kind)
             for run in (0, 1) for episode in (0, 1) for kind in ("deterministic", "perturbed")]
    assert len(set(seeds)) == len(seeds) == 8


def _log_pi_by_hand(mean: np.ndarray, log_std: np.ndarray, action: np.ndarray, replaced: bool) -> float:
    """ln π(a|s) of a tanh policy: ln N(u; μ, σ²) − Σ ln(1 − a²), u = μ for the policy's own action, else atanh(a)."""
    u = np.arctanh(action) if replaced else mean
    log_normal = np.sum(-0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi))
    return float(log_normal - np.sum(np.log(1.0 - np.tanh(u) ** 2)))


@pytest.mark.parametrize("p", [0.0, 1.0])
def test_test_episodes_score_the_executed_actions_under_the_policy(trained_db, p):
    """The stored ln π per test episode is the mean over its steps of ln π(a|s), recomputed here with NumPy."""
    policy = load_policy(results.runs(trained_db).policy_path[0])
    env = PerturbAction(gym.make("Pendulum-v1", max_episode_steps=4), p, 0.2)
    episode = run_episode(policy_act(policy), env, 11, np.full(1, -2.0), np.full(1, 2.0))
    env = gym.make("Pendulum-v1", max_episode_steps=4)
    obs, _ = env.reset(seed=11)
    rng = np.random.default_rng([11, 1])
    values = []
    for _ in range(4):
        with torch.no_grad():
            mean, log_std = (x.reshape(-1).double().numpy() for x in
                             policy.actor.distribution(torch.as_tensor(obs, dtype=torch.float32).reshape(1, 1, -1)))
        action, replaced = np.tanh(mean), False
        if p > 0 and rng.random() < p:
            action, replaced = 0.2 * np.tanh(rng.standard_normal(mean.shape)), True
        values.append(_log_pi_by_hand(mean, log_std, action, replaced))
        obs, *_ = env.step(action * 2.0)  # Pendulum's actions lie in [−2, 2]
    assert episode[1] == 4 and episode[3] == pytest.approx(np.mean(values), rel=1e-4, abs=1e-4)


def test_eval_stores_n_rows_per_set_and_adds_only_new_settings(trained_db):
    summary = run_eval(trained_db, "ev", perturb=True, workers=1)
    assert sorted(summary.tested) == [(1, "deterministic"), (1, "perturbed"), (2, "deterministic"), (2, "perturbed")]
    tests = results.tests(trained_db, "ev")
    assert tests.groupby(["run_id", "kind"]).size().tolist() == [3, 3, 3, 3]  # the experiment's test_episodes
    perturbed = tests[tests.kind == "perturbed"]
    assert set(perturbed.p) == {0.2} and set(perturbed.amplitude) == {0.2}  # Pendulum: p = 0.2
    again = run_eval(trained_db, "ev", perturb=True, workers=1)
    assert again.tested == [] and again.skipped == 4
    more = run_eval(trained_db, "ev", episodes=5, workers=1)  # a new setting adds a new test set
    assert len(more.tested) == 2
    tests = results.tests(trained_db, "ev")
    assert len(tests) == 12 + 10
    # the stored deterministic returns equal a fresh evaluation of the same policy (reproducible)
    run = results.runs(trained_db).iloc[0]
    fresh = evaluate_policy(load_policy(run.policy_path), int(run.seed), 3, "deterministic")
    stored = tests[(tests.run_id == run.run_id) & (tests.kind == "deterministic")].head(3)
    np.testing.assert_allclose(stored.episode_return, [r[0] for r in fresh])
    np.testing.assert_allclose(stored.log_pi, [r[3] for r in fresh])
    # the perturbation's squash is recorded: the runs' own (tanh) by default; another one is another test set
    assert set(tests.loc[tests.kind == "perturbed", "perturb_squash"]) == {"tanh"}
    assert set(tests.loc[tests.kind == "deterministic", "perturb_squash"]) == {""}
    squareplus = run_eval(trained_db, "ev", perturb=True, workers=1, perturb_squash="squareplus")
    assert sorted(squareplus.tested) == [(1, "perturbed"), (2, "perturbed")]
    assert set(results.tests(trained_db, "ev").perturb_squash) == {"", "tanh", "squareplus"}
    with pytest.raises(ConfigError, match="--perturb-squash = 'sqareplus': expected one of 'tanh', 'squareplus'"):
        run_eval(trained_db, "ev", perturb=True, workers=1, perturb_squash="sqareplus")


def test_corrupt_policy_is_reported_and_nothing_is_lost(trained_db, tmp_path):
    import shutil
    import sqlite3

    db = str(tmp_path / "copy.db")
    shutil.copy(trained_db, db)
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    conn = sqlite3.connect(db)
    conn.execute("UPDATE runs SET policy_path = ? WHERE run_id = 1", (str(broken),))
    conn.commit()
    conn.close()
    before = len(results.tests(db))
    summary = run_eval(db, "ev", episodes=2, workers=1)
    assert "corrupt" in summary.errors[1]
    assert [r for r, _ in summary.tested] == [2]
    assert len(results.tests(db)) == before + 2


def test_render_one_policy_to_a_gif_or_say_why_not(trained_db, tmp_path):
    from slackrl.errors import SlackrlError
    from slackrl.evaluation.render import render_policy

    run = results.runs(trained_db).iloc[0]
    out = tmp_path / "episode.gif"
    try:
        import pygame  # noqa: F401  (classic-control rendering needs it: the 'video' extra)
    except ImportError:
        with pytest.raises(SlackrlError, match="cannot render offscreen"):
            render_policy(run.policy_path, int(run.seed), out, max_steps=5)
        return
    frames = render_policy(run.policy_path, int(run.seed), out, max_steps=5)
    images = gif_frames(out)
    assert frames == len(images) == 6  # the reset's frame and one per step
    assert {image.shape for image in images} == {(500, 500, 3)}  # gymnasium's Pendulum draws 500 × 500 pixels
    for image in images:
        assert_drawn(image)
    assert any((a != b).any() for a, b in zip(images, images[1:]))  # the pendulum moves
    with pytest.raises(SlackrlError, match="expected a .mp4 or .gif"):
        render_policy(run.policy_path, int(run.seed), tmp_path / "x.avi")
