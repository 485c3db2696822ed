"""PerturbAction follows the documented protocol, slackrl's own perturbed tests go through it, and an SB3 SAC model
imported with `slackrl eval --import-sb3` scores what SB3's own predict() scores under the same protocol."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from slackrl import results
from slackrl.cli import app
from slackrl.errors import ConfigError
from slackrl.evaluation.episodes import episode_seed, evaluate_act
from slackrl.evaluation.wrappers import PerturbAction

runner = CliRunner()


class Recorder(gym.Wrapper):
    """Keeps every action that reaches the environment."""

    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action, dtype=np.float64))
        return self.env.step(action)


def test_perturb_action_replaces_with_probability_p_by_squashed_noise_mapped_onto_the_box():
    p, amplitude, seed, steps = 0.3, 0.2, 5, 200
    env = PerturbAction(Recorder(gym.make("Pendulum-v1")), p, amplitude)  # Pendulum's box: [-2, 2]
    env.reset(seed=seed)
    flags = [env.step(np.array([1.5]))[4]["perturbed"] for _ in range(steps)]
    # the protocol, written out: per step one uniform draw, and on replacement one normal per action dimension
    rng = np.random.default_rng([seed, 1])
    expected = []
    for _ in range(steps):
        if rng.random() < p:
            expected.append(np.array([-2.0 + (amplitude * np.tanh(rng.standard_normal(1))[0] + 1.0) * 0.5 * 4.0]))
        else:
            expected.append(np.array([1.5]))
    np.testing.assert_array_equal(np.concatenate(env.env.actions), np.concatenate(expected))
    assert flags == [a[0] != 1.5 for a in expected]
    assert all(abs(a[0]) <= 2 * amplitude for a, f in zip(env.env.actions, flags) if f)
    assert 0.2 < np.mean(flags) < 0.4
    env.reset(seed=seed)  # reseeding reproduces the stream
    assert [env.step(np.array([1.5]))[4]["perturbed"] for _ in range(steps)] == flags


def test_perturb_action_rejects_bad_settings():
    with pytest.raises(ConfigError, match="p = 1.5"):
        PerturbAction(gym.make("Pendulum-v1"), 1.5)
    with pytest.raises(ConfigError, match="Box action space"):
        PerturbAction(gym.make("CartPole-v1"), 0.1)


def test_slackrl_perturbed_tests_are_the_wrapper_protocol():
    """slackrl's perturbed test of a policy equals a plain loop over gym + PerturbAction with that policy."""
    def act(obs):
        return np.tanh(np.array([obs[2] * 0.3 - obs[0]]))  # any deterministic policy in (−1, 1)

    ours = evaluate_act(act, "Pendulum-v1", 11, 3, "perturbed", 0.5, 0.2)
    env = PerturbAction(gym.make("Pendulum-v1"), 0.5, 0.2)
    for i, (ret, length, *_) in enumerate(ours):
        obs, _ = env.reset(seed=episode_seed(11, i, "perturbed"))
        total, n, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(-2.0 + (act(obs).astype(np.float64) + 1.0) * 0.5 * 4.0)  # onto [−2, 2]
            total, n, done = total + float(reward), n + 1, terminated or truncated
        assert (ret, length) == (pytest.approx(total, rel=1e-12), n)


# ------------------------------------------------------------------ SB3 import
@pytest.fixture(scope="module")
def sb3_model(tmp_path_factory):
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.logger import Logger

    path = tmp_path_factory.mktemp("sb3") / "sac.zip"
    model = sb3.SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=50, batch_size=16, seed=0,
                    policy_kwargs={"net_arch": [16, 16]}, verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's own would leave a folder in the temp dir
    model.learn(150)
    model.save(path)
    return path, sb3.SAC.load(path, device="cpu")


def _sb3_returns(model, seed: int, n: int, kind: str, p: float = 0.0) -> list[float]:
    """SB3's own deterministic predict() under the same seeds (and PerturbAction for the perturbed kind)."""
    env = PerturbAction(gym.make("Pendulum-v1"), p, 0.2)
    out = []
    for i in range(n):
        obs, _ = env.reset(seed=episode_seed(seed, i, kind))
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        out.append(total)
    return out


def test_import_sb3_stores_tests_equal_to_sb3s_own_predict(sb3_model, tmp_path):
    path, model = sb3_model
    db = str(tmp_path / "b.db")
    args = ["eval", "--import-sb3", str(path), "--task", "Pendulum-v1", "--seed", "3", "-e", "base", "-n", "3",
            "--db", db]
    result = runner.invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "run 1 (sb3-sac, Pendulum-v1, seed 3): tested 2 test sets" in result.output
    run = results.runs(db).iloc[0]
    assert (run.method, run.origin, run.status, run.act_dim) == ("sb3-sac", "imported", "finished", 1)
    assert run.config["import"]["sha256"] and run.config["test"]["perturb_p"] == 0.2
    tests = results.tests(db)
    det = tests[tests.kind == "deterministic"].episode_return.to_numpy()
    pert = tests[tests.kind == "perturbed"].episode_return.to_numpy()
    np.testing.assert_allclose(det, _sb3_returns(model, 3, 3, "deterministic"), rtol=1e-4)
    np.testing.assert_allclose(pert, _sb3_returns(model, 3, 3, "perturbed", 0.2), rtol=1e-4)
    again = runner.invoke(app, args, catch_exceptions=False)  # the same model again: the same run, nothing new
    assert again.exit_code == 0 and "run 1 " in again.output and "tested 0 test sets · skipped 2" in again.output
    for command in ("runs", "status"):  # the monitoring commands read a database holding an imported run
        shown = runner.invoke(app, [command, "--db", db])
        assert shown.exit_code == 0 and "sb3-sac" in shown.output, shown.output
    quick = runner.invoke(app, ["eval", "-n", "2", "--db", db])  # a quick look: another test set, and said so
    assert quick.exit_code == 0 and "tested 1 test sets" in quick.output
    assert ("note: adding 2-episode deterministic tests to 1 run that have 3-episode ones: a separate test set"
            in " ".join(quick.output.split()))


def test_an_imported_baseline_appears_beside_the_experiments_runs(sb3_model, tmp_path):
    from slackrl.experiments import Budget, Experiment
    from slackrl.records import EpisodeEnded, RunFinished, RunStarted, TaskFacts
    from slackrl.report import data as rdata
    from slackrl.store import StoreWriter, connect

    path, _ = sb3_model
    db = tmp_path / "m.db"
    conn = connect(db)
    writer = StoreWriter(conn)
    experiment = Experiment("mix", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 100), test_episodes=2)
    (row,) = writer.register(experiment, experiment.runs(), {"Pendulum-v1": TaskFacts(1, "Other")})
    writer.write([RunStarted(1), EpisodeEnded(1, episode=0, env_step=100, episode_return=-900.0, length=100,
                                              wall_time=1.0), RunFinished(1, policy_path="none.pt")])
    writer.add_test_set(1, "deterministic", 0.0, 0.0, [(-800.0, 200, 0.5), (-700.0, 200, 0.5)])
    conn.close()
    result = runner.invoke(app, ["eval", "--import-sb3", str(path), "--task", "Pendulum-v1", "--seed", "0",
                                 "--db", str(db)], catch_exceptions=False)  # the only experiment: 'mix'
    assert result.exit_code == 0, result.output
    data = rdata.load(db, "mix")
    assert data.methods == ["sac", "sb3-sac"] and sorted(data.runs.run_id) == [1, 2]
    assert len(data.tests[data.tests.method == "sb3-sac"]) == 2 * 2  # the experiment's test_episodes, both kinds
    assert data.superseded is None  # imported runs belong to no config and are never superseded


def test_import_sb3_rejects_a_wrong_task_and_a_non_model(sb3_model, tmp_path):
    path, _ = sb3_model
    db = str(tmp_path / "w.db")
    wrong = runner.invoke(app, ["eval", "--import-sb3", str(path), "--task", "MountainCarContinuous-v0", "--seed", "0",
                                "-e", "x", "--db", db])
    assert wrong.exit_code == 2 and "an SB3 model for 3 observations and 1 actions" in wrong.output
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip")
    bad = runner.invoke(app, ["eval", "--import-sb3", str(junk), "--task", "Pendulum-v1", "--seed", "0", "-e", "x",
                              "--db", db])
    assert bad.exit_code == 1 and "is not a zip archive" in bad.output
    missing = runner.invoke(app, ["eval", "--import-sb3", str(path), "--db", db])
    assert missing.exit_code == 2 and "needs --task TASK and --seed SEED" in missing.output
