"""Coloured exploration noise: 1/f^β sequences checked against the definition (unit variance at every step, the
power spectrum's slope −β, white noise uncorrelated), and the learner's rollout using them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from slackrl.algo.colored_noise import ColoredRolloutNoise, powerlaw_noise


def columns(beta: float, steps: int, width: int, seed: int = 0) -> np.ndarray:
    return powerlaw_noise(beta, steps, width, torch.Generator().manual_seed(seed)).numpy().astype(np.float64)


@pytest.mark.parametrize("beta", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("steps", [1000, 999])
def test_every_step_is_standard_normal_across_sequences(beta, steps):
    """Over 4000 independent sequences, each step's ε has mean 0 and variance 1 (the policy's ln π assumes
    ε ~ N(0, 1) at each step), at the first, middle and last step alike: the noise is stationary."""
    x = columns(beta, steps, 4000)  # (steps, sequences)
    for t in (0, steps // 2, steps - 1):
        assert abs(x[t].mean()) < 0.08, (t, x[t].mean())
        assert x[t].var() == pytest.approx(1.0, abs=0.1), (t, x[t].var())
    assert x.var(axis=1).mean() == pytest.approx(1.0, abs=0.05)
    assert x.dtype == np.float64 and x.shape == (steps, 4000)


@pytest.mark.parametrize("beta", [1.0, 2.0])
def test_the_power_spectrum_falls_as_one_over_f_to_the_beta(beta):
    """The mean periodogram of 500 sequences of 1024 steps, fitted in log-log over the frequencies 2/1024 to
    1/4, has slope −β: the definition of 1/f^β noise."""
    x = columns(beta, 1024, 500, seed=1)
    power = (np.abs(np.fft.rfft(x, axis=0)) ** 2).mean(axis=1)
    k = np.arange(2, 257)
    slope = np.polyfit(np.log(k), np.log(power[k]), 1)[0]
    assert slope == pytest.approx(-beta, abs=0.1)


def test_pink_and_red_noise_are_correlated_across_steps_where_white_is_not():
    """Lag-one autocorrelation: about 0 for β = 0 (white: each step drawn anew), clearly positive for pink, near 1
    for red (a random walk's increments integrated)."""
    def lag_one(beta):
        x = columns(beta, 1000, 200, seed=2)
        x = x - x.mean(axis=0)
        return float((x[1:] * x[:-1]).sum() / (x * x).sum())

    assert abs(lag_one(0.0)) < 0.02
    assert lag_one(1.0) > 0.5
    assert lag_one(2.0) > 0.95


def test_a_sequence_needs_two_steps():
    with pytest.raises(ValueError, match="steps = 1: a coloured-noise sequence needs at least 2 steps"):
        columns(1.0, 1, 3)


def test_the_rollout_noise_follows_its_sequence_restarts_per_episode_and_spares_idle_members():
    """Member 0's ε are its sequence's rows in order, whatever member 1 does; a member that does not explore
    consumes nothing; after a restart a new sequence begins, drawn from the member's generator."""
    def gens():
        return [torch.Generator().manual_seed(10), torch.Generator().manual_seed(11)]

    expected = powerlaw_noise(1.0, 50, 3, torch.Generator().manual_seed(10))
    both, alone = ColoredRolloutNoise(1.0, 2, 3, 50), ColoredRolloutNoise(1.0, 2, 3, 50)
    g_both, g_alone = gens(), gens()
    for t in range(50):
        from_both = both.draw(g_both, np.array([True, True]), torch.device("cpu"))
        from_alone = alone.draw(g_alone, np.array([True, t % 2 == 0]), torch.device("cpu"))
        torch.testing.assert_close(from_both[0, 0], expected[t])
        torch.testing.assert_close(from_alone[0, 0], expected[t])
        if t % 2:
            assert torch.equal(from_alone[1], torch.zeros(1, 3))
    both.restart(0)
    copy_of_stream = torch.Generator()
    copy_of_stream.set_state(g_both[0].get_state())
    following = powerlaw_noise(1.0, 50, 3, copy_of_stream)
    torch.testing.assert_close(both.draw(g_both, np.array([True, False]), torch.device("cpu"))[0, 0], following[0])


def test_a_learner_with_pink_exploration_acts_with_correlated_noise(tiny_config):
    """Before any update, μ(s) and σ(s) of a constant observation are constant, so the actions' lag-one
    autocorrelation is the noise's: near 0 with white exploration, high with pink; ln π is the same function of ε
    either way (its mean over a sequence stays that of N(0, 1) draws)."""
    from slackrl.algo.learner import Learner

    def actions(color):
        config = dataclasses.replace(tiny_config, exploration_color=color, precision="fp32")
        learner = Learner(config, 3, 1, [0], ["sac"], episode_steps=400)
        out = [learner.act(np.zeros((1, 3), np.float32), np.array([True])) for _ in range(400)]
        return np.array([a[0, 0] for a, _ in out]), np.array([lp[0] for _, lp in out])

    def lag_one(a):
        a = a - a.mean()
        return float((a[1:] * a[:-1]).sum() / (a * a).sum())

    white, white_log_pi = actions(0.0)
    pink, pink_log_pi = actions(1.0)
    assert abs(lag_one(white)) < 0.15
    assert lag_one(pink) > 0.5
    assert pink_log_pi.mean() == pytest.approx(white_log_pi.mean(), abs=0.3)


def test_the_colour_is_checked_and_belongs_to_continuous_actions(tmp_path):
    from typer.testing import CliRunner

    from slackrl.cli import app
    from slackrl.config import build_config
    from slackrl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^exploration_color = 3.0 is out of range: expected a number in \[0, 2\]$"):
        build_config("sb3", {"exploration_color": 3.0})
    result = CliRunner().invoke(app, ["train", "--task", "CartPole-v1", "--steps", "10", "--set",
                                      "exploration_color=1", "--db", str(tmp_path / "x.db"), "--quiet"])
    assert result.exit_code == 2 and "exploration_color applies to continuous (Box) actions only" in result.output


def test_a_resumed_run_with_pink_exploration_equals_the_uninterrupted_one(tiny_config, tmp_path, one_torch_thread):
    """A checkpoint falls between episodes, and each episode's sequence is drawn from the member's rollout stream
    at its first action: a resumed run explores, and so trains, as the uninterrupted one."""
    from slackrl.train.trainer import MemberSpec
    from tests.resume_check import check_resume_equals_uninterrupted

    config = dataclasses.replace(tiny_config, exploration_color=1.0, checkpoint_every=1, precision="fp32")
    check_resume_equals_uninterrupted("Pendulum-v1", config, (MemberSpec(1, "slack", 4), MemberSpec(2, "sac", 5)),
                                      3, 1, tmp_path)
