"""Discrete actions: SAC-Discrete's exact expectations against hand-worked numbers, the discrete Δ̄ and ε, the tasks,
bad spaces and misplaced options, and a discrete run through sweep, checkpoint/resume, eval and report."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from slackrl.algo.buffer import Batch, StatesBetween
from slackrl.algo.discrete import (
    CategoricalActor,
    DiscreteLearner,
    actor_loss,
    expected_log_pi,
    sample_categorical,
    soft_value,
)
from slackrl.algo.temperature import check_delta_bar, delta_bar
from slackrl.cli import app
from slackrl.config import build_config
from slackrl.errors import ConfigError, TaskError
from slackrl.evaluation.driver import run_eval
from slackrl.evaluation.episodes import evaluate_policy, perturb_discrete, policy_act, run_episode
from slackrl.evaluation.wrappers import PerturbDiscreteAction
from slackrl.experiments import Budget, Experiment, TaskSettings, config_hash
from slackrl.report import build_report
from slackrl.store import StoreWriter, connect, results
from slackrl.sweep.scheduler import SweepOptions, run_experiment, validate_experiment
from slackrl.train.envs import make_env, task_info
from slackrl.train.policy import Policy, load_policy
from slackrl.train.trainer import MemberSpec
from tests.helpers import N_ACTIONS, OBS, run_updates
from tests.resume_check import check_resume_equals_uninterrupted

LN2, LN3 = math.log(2.0), math.log(3.0)
TINY = {"hidden": [16, 16], "batch_size": 16, "learning_starts": 40, "checkpoint_every": 0}


# ----------------------------------------------------------------------------- the exact expectations
def test_expectations_over_two_actions_match_hand_computation():
    # logits (0, ln 3): π = (1/4, 3/4), ln π = (−ln 4, ln 3 − ln 4); Q = (2, −1), α = 2
    log_probs = torch.log_softmax(torch.tensor([[[0.0, LN3]]]), dim=-1)
    q, alpha = torch.tensor([[[2.0, -1.0]]]), torch.tensor([2.0])
    sum_pi_log_pi = 0.25 * -math.log(4) + 0.75 * math.log(0.75)  # = −0.562335
    assert expected_log_pi(log_probs).item() == pytest.approx(-0.562335, abs=1e-6)
    assert expected_log_pi(log_probs).item() == pytest.approx(sum_pi_log_pi, abs=1e-6)
    # V = Σ π (Q − α ln π) = (0.5 − 0.75) − 2 (−0.562335) = 0.874671
    assert soft_value(log_probs, q, alpha).item() == pytest.approx(0.874671, abs=1e-5)
    assert actor_loss(log_probs, q, alpha).item() == pytest.approx(-0.874671, abs=1e-5)


def test_expectations_keep_members_and_samples_apart():
    # member 0: π = (1/4, 1/2, 1/4) at both states; member 1: uniform π = (1/3, 1/3, 1/3) and Q differing by state
    logits = torch.tensor([[[0.0, LN2, 0.0]] * 2, [[5.0, 5.0, 5.0]] * 2])
    q = torch.tensor([[[1.0, 1.0, 4.0], [1.0, 1.0, 4.0]], [[3.0, 0.0, 0.0], [0.0, 0.0, 6.0]]])
    alpha = torch.tensor([0.5, 1.0])
    log_probs = torch.log_softmax(logits, dim=-1)
    # member 0: Σ π ln π = −1.5 ln 2; Σ π Q = 1/4 + 1/2 + 1 = 1.75; V = 1.75 + 0.75 ln 2 at both states
    # member 1: Σ π ln π = −ln 3; V = Σ Q / 3 + ln 3 = 1 + ln 3 and 2 + ln 3; actor loss −(1.5 + ln 3)
    torch.testing.assert_close(expected_log_pi(log_probs), torch.tensor([[-1.5 * LN2] * 2, [-LN3] * 2]))
    torch.testing.assert_close(soft_value(log_probs, q, alpha),
                               torch.tensor([[1.75 + 0.75 * LN2] * 2, [1 + LN3, 2 + LN3]]))
    torch.testing.assert_close(actor_loss(log_probs, q, alpha), torch.tensor([-(1.75 + 0.75 * LN2), -(1.5 + LN3)]))


def test_sampling_inverts_the_cdf():
    log_probs = torch.log(torch.tensor([0.25, 0.5, 0.25])).expand(6, 3)  # CDF 0.25, 0.75, 1
    uniform = torch.tensor([0.0, 0.2, 0.3, 0.74, 0.76, 0.9999999])
    assert sample_categorical(log_probs, uniform).tolist() == [0, 0, 1, 1, 2, 2]


def _constant_learner(methods: list[str], n_step: int = 1) -> DiscreteLearner:
    """A learner whose networks ignore the state: zero weights, so every output is its last layer's bias —
    π = (1/4, 1/2, 1/4), Q1 = (1, 2, 4), Q2 = (2, 1, 5), z(s) = 0 (Δ = Δ̄ · sigmoid(0) = Δ̄ / 2) — and a learning
    rate too small to move them within one update."""
    config = build_config("sb3", {"hidden": [4], "batch_size": 2, "lr": 1e-9, "gamma": 0.9, "init_alpha": 0.5,
                                   "precision": "fp32", "n_step": n_step})
    learner = DiscreteLearner(config, 2, 3, list(range(len(methods))), methods)
    with torch.no_grad():
        for module in (learner.actor, learner.critic, learner.temperature):
            for p in module.parameters():
                if p.dim() == 4:  # the member-batched layers' weights and biases (ln α is 1-D)
                    p.zero_()
        learner.actor.net.out.bias[:, 0, 0] = torch.log(torch.tensor([0.25, 0.5, 0.25]))
        learner.critic.net.out.bias[:, 0, 0] = torch.tensor([1.0, 2.0, 4.0])
        learner.critic.net.out.bias[:, 1, 0] = torch.tensor([2.0, 1.0, 5.0])
        learner.critic_target.load_state_dict(learner.critic.state_dict())
    return learner


def test_an_n_step_target_adds_the_entropy_bonus_of_each_state_in_between_by_hand():
    """n = 3, γ = 0.9, α = 0.5, π = (1/4, 1/2, 1/4) everywhere: each state where the agent acts adds −α Σ π ln π =
    0.75 ln 2 at its γ^k. The first transition sums K = 3 rewards (r̂ = 1) and bootstraps; the second terminates after
    K = 2 (r̂ = 2), so one state lies in between and nothing is bootstrapped."""
    learner = _constant_learner(["sac"], n_step=3)
    batch = Batch(obs=torch.randn(1, 2, 2), act=torch.full((1, 2, 1), 2.0), rew=torch.tensor([[1.0, 2.0]]),
                  next_obs=torch.randn(1, 2, 2), term=torch.tensor([[0.0, 1.0]]),
                  discount=torch.tensor([[0.729, 0.81]]),
                  between=StatesBetween(torch.randn(1, 2, 2, 2), torch.tensor([[[0.9, 0.81], [0.9, 0.0]]])))
    out = learner.update(batch, np.ones(1, dtype=bool))
    # y1 = 1 + 0.75 ln 2 (0.9 + 0.81) + 0.729 (1.75 + 0.75 ln 2) = 1 + 0.888961 + 1.654728; y2 = 2 + 0.75 ln 2 · 0.9
    y1, y2 = 3.543689, 2.467874
    # Q1(s, 2) = 4, Q2(s, 2) = 5: the batch mean of Σ_i ½ (y − Q_i)² = ½ (1.164530 + 4.379536)
    torch.testing.assert_close(out.critic_loss, torch.tensor([2.772033]), rtol=0, atol=1e-5)
    assert 0.5 * ((0.5 * (y1 - 4) ** 2 + 0.5 * (y1 - 5) ** 2) + (0.5 * (y2 - 4) ** 2 + 0.5 * (y2 - 5) ** 2)) == (
        pytest.approx(2.772033, abs=1e-5))


def test_one_update_of_sac_and_slack_members_matches_hand_computation():
    learner = _constant_learner(["sac", "slack"])
    # two transitions per member, both taking action 2 with reward 1: the first goes on, the second terminates
    batch = Batch(obs=torch.randn(2, 2, 2), act=torch.full((2, 2, 1), 2.0), rew=torch.ones(2, 2),
                  next_obs=torch.randn(2, 2, 2), term=torch.tensor([[0.0, 1.0]] * 2))
    out = learner.update(batch, np.ones(2, dtype=bool))
    # min Q = (1, 1, 4); V(s') = Σ π (min Q − α ln π) = 1.75 + 0.5 · 1.5 ln 2; y = 1 + 0.9 V, and y = 1 when terminal
    y0 = 1 + 0.9 * (1.75 + 0.75 * LN2)  # = 3.042874
    assert y0 == pytest.approx(3.042874, abs=1e-6)
    # Q1(s, 2) = 4, Q2(s, 2) = 5: the critic loss is the batch mean of Σ_i ½ (y − Q_i)²
    critic = 0.5 * ((0.5 * (y0 - 4) ** 2 + 0.5 * (y0 - 5) ** 2) + (0.5 * 9 + 0.5 * 16))  # = 7.436608
    torch.testing.assert_close(out.critic_loss, torch.full((2,), critic))
    assert critic == pytest.approx(7.436608, abs=1e-5)
    # actor: Σ π (α ln π − min Q) = 0.5 (−1.5 ln 2) − 1.75
    torch.testing.assert_close(out.actor_loss, torch.full((2,), -0.75 * LN2 - 1.75))
    torch.testing.assert_close(out.log_pi, torch.full((2,), -1.5 * LN2))
    # H* = 0.5 ln 3 (the default fraction); Δ̄ = ln 3 − H* = 0.5 ln 3, Δ = Δ̄ / 2; α loss −ln α (Σ π ln π + H* + Δ)
    h_star, delta = 0.5 * LN3, 0.25 * LN3
    assert learner.target_entropy == pytest.approx(h_star)
    sac_alpha_loss = -math.log(0.5) * (-1.5 * LN2 + h_star)  # = −0.339930
    slack_alpha_loss = -math.log(0.5) * (-1.5 * LN2 + h_star + delta)  # = −0.149555
    torch.testing.assert_close(out.alpha_loss, torch.tensor([sac_alpha_loss, slack_alpha_loss]))
    assert (sac_alpha_loss, slack_alpha_loss) == pytest.approx((-0.339930, -0.149555), abs=1e-6)
    # Δ loss: e = Σ π ln π + H* + Δ = −0.215762, |e| > ε = 0.05 ln 3 = 0.054931, so the loss is |e|
    assert math.isnan(out.delta[0]) and math.isnan(out.delta_loss[0])
    assert out.delta[1].item() == pytest.approx(delta, abs=1e-6)
    assert out.delta_loss[1].item() == pytest.approx(0.215762, abs=1e-6)
    assert learner.epsilon == pytest.approx(0.05 * LN3)


@pytest.mark.parametrize("rule", ["tsoft", "at-soft", "cat-soft"])
def test_every_target_rule_updates_the_q_of_all_actions_per_member(rule):
    """The target rules act on the critics' parameters: with Q(s, ·) they run unchanged, each member's target
    following its own critics (a SAC member of a mixed group against its lone run), and the target moves."""
    config = build_config("sb3", {"hidden": [16], "batch_size": 16, "target_update": rule, "tau": 0.5})
    group, group_hist = run_updates(config, [31, 32], ["slack", "sac"], 4, discrete=True)
    lone, lone_hist = run_updates(config, [32], ["sac"], 4, discrete=True)
    for g, alone in zip(group_hist, lone_hist):
        torch.testing.assert_close(g.critic_loss[1], alone.critic_loss[0], rtol=1e-4, atol=1e-5)
    for key, value in lone.critic_target.state_dict().items():
        torch.testing.assert_close(group.critic_target.state_dict()[key][1], value[0], rtol=1e-4, atol=1e-5)
    fresh = DiscreteLearner(config, OBS, N_ACTIONS, [32], ["sac"])  # the same initial weights, never updated
    moved = [not torch.equal(fresh.critic_target.state_dict()[k], v) for k, v in lone.critic_target.state_dict().items()]
    assert all(moved)


# ----------------------------------------------------------------------------- Δ̄, H* and ε for discrete actions
def test_discrete_delta_bar_target_entropy_and_epsilon():
    # eq. (11), discrete: Δ̄ = ln |A| − H*; with |A| = 4 and H* = 0.5 ln 4 = ln 2 it is ln 2
    assert delta_bar(4, LN2, discrete=True) == pytest.approx(LN2)
    assert delta_bar(4, LN2, discrete=False) == pytest.approx(4 * LN2 - LN2)  # |A| ln 2 − H*
    config = build_config("sb3")
    assert config.entropy_target(4, discrete=True) == pytest.approx(LN2)  # 0.5 · ln 4
    assert config.entropy_target(4, discrete=False) == -4.0
    sacd = build_config("sb3", {"target_entropy_fraction": 0.98})
    assert delta_bar(4, sacd.entropy_target(4, True), discrete=True) == pytest.approx(0.02 * math.log(4))
    assert config.slack_epsilon(4, discrete=True) == pytest.approx(0.05 * math.log(4))
    assert config.slack_epsilon(3, discrete=False) == pytest.approx(0.15)
    assert check_delta_bar(2, LN2, discrete=True) == pytest.approx(0.0)
    with pytest.raises(ConfigError, match=r"Δ̄ = -0.307 < 0; expected target_entropy ≤ ln \|A\| = 0.693"):
        check_delta_bar(2, 1.0, discrete=True)
    with pytest.raises(ConfigError, match=r"target_entropy_fraction = 1.5 is out of range: expected a number in \[0, 1\]"):
        build_config("sb3", {"target_entropy_fraction": 1.5})


# ----------------------------------------------------------------------------- tasks and bad input
def test_discrete_tasks_report_their_number_of_actions():
    cartpole, acrobot = task_info("CartPole-v1"), task_info("Acrobot-v1")
    assert (cartpole.discrete, cartpole.act_dim, cartpole.obs_dim, cartpole.simulator) == (True, 2, 4, "Other")
    assert (acrobot.discrete, acrobot.act_dim, acrobot.obs_dim) == (True, 3, 6)
    assert cartpole.facts().action_space == "discrete" and task_info("Pendulum-v1").facts().action_space == "box"


def test_minatar_games_by_alias_flattened_and_time_limited():
    pytest.importorskip("minatar")
    info = task_info("BreakoutMA")
    assert (info.task, info.discrete, info.act_dim, info.obs_dim) == ("MinAtar/Breakout-v1", True, 3, 10 * 10 * 4)
    assert (info.simulator, info.max_episode_steps) == ("MinAtar", 10_000)
    assert task_info("SpaceInvadersMA").act_dim == 4


def test_lunar_lander_where_box2d_is_installed():
    pytest.importorskip("Box2D")
    info = task_info("LunarLander-v3")
    assert (info.discrete, info.act_dim, info.obs_dim) == (True, 4, 8)


@pytest.mark.parametrize("task, message", [
    ("tests.space_envs:MultiDiscreteActions-v0", "has a MultiDiscrete([3 2]) action space; slackrl supports Box "
                                                 "(continuous) and Discrete action spaces"),
    ("tests.space_envs:DictObservations-v0", "has a Dict('position': Box(-1.0, 1.0, (2,), float32)) observation "
                                             "space; slackrl supports Box observations only"),
    ("tests.space_envs:OneAction-v0", "has a Discrete(1) action space: expected Discrete(n) with n ≥ 2 actions"),
])
def test_unsupported_spaces_are_named_in_one_line(task, message, tmp_path):
    with pytest.raises(TaskError) as info:
        make_env(task)
    assert message in str(info.value) and "\n" not in str(info.value)
    result = CliRunner().invoke(app, ["train", "--task", task, "--steps", "10", "--db", str(tmp_path / "x.db"),
                                      "--quiet"])
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output


def _experiment(tasks, **kwargs) -> Experiment:
    return Experiment("d", tuple(tasks), ("sac", "slack"), (0,), Budget("steps", 100), **kwargs)


def test_options_of_the_other_action_space_are_rejected_not_ignored(tmp_path):
    with pytest.raises(ConfigError, match=r"^experiment 'd', task 'CartPole-v1': log_std_min applies to continuous \(Box\)"
                                          r" actions only, and this task has Discrete\(2\) actions"):
        validate_experiment(_experiment(["Pendulum-v1", "CartPole-v1"], overrides={"log_std_min": -5.0}))
    with pytest.raises(ConfigError, match=r"task 'Pendulum-v1': target_entropy_fraction applies to discrete actions only"):
        validate_experiment(_experiment(["Pendulum-v1"], variants={"sacd": {"target_entropy_fraction": 0.98}}))
    # set per task, each where it applies: accepted
    per_task = {"Pendulum-v1": TaskSettings(overrides={"log_std_min": -5.0}),
                "CartPole-v1": TaskSettings(overrides={"target_entropy_fraction": 0.98})}
    facts = validate_experiment(_experiment(["Pendulum-v1", "CartPole-v1"], per_task=per_task))
    assert {t: f.action_space for t, f in facts.items()} == {"Pendulum-v1": "box", "CartPole-v1": "discrete"}
    # the perturbation noise's map and amplitude: Box actions only (a discrete action is replaced by a random one)
    with pytest.raises(ConfigError, match=r"^experiment 'd', task 'CartPole-v1': perturb_squash applies to continuous"
                                          r" \(Box\) actions only, and this task has Discrete\(2\) actions: set it in the"
                                          r" \[experiments.NAME.task.TASK\] tables"):
        validate_experiment(_experiment(["Pendulum-v1", "CartPole-v1"], perturb_squash="squareplus"))
    with pytest.raises(ConfigError, match=r"task 'CartPole-v1': perturb_amplitude applies to continuous \(Box\)"):
        validate_experiment(_experiment(["CartPole-v1"], per_task={"CartPole-v1": TaskSettings(perturb_amplitude=0.5)}))
    validate_experiment(_experiment(["Pendulum-v1", "CartPole-v1"],
                                    per_task={"Pendulum-v1": TaskSettings(perturb_squash="squareplus",
                                                                          perturb_amplitude=0.5)}))
    # squash also picks Δ's [0, 1] map, so it applies to discrete tasks too
    validate_experiment(_experiment(["CartPole-v1"], overrides={"squash": "squareplus"}))
    result = CliRunner().invoke(app, ["train", "--task", "CartPole-v1", "--steps", "10", "--set", "log_std_max=1",
                                      "--db", str(tmp_path / "x.db"), "--quiet"])
    assert result.exit_code == 2 and "log_std_max applies to continuous (Box) actions only" in result.output
    assert len([line for line in result.output.splitlines() if line.strip()]) == 1, result.output


def test_discrete_perturbation_replaces_at_rate_p_by_uniform_actions():
    rng = np.random.default_rng(0)
    action = np.array([1.0])
    n, p = 20_000, 0.2
    draws = [perturb_discrete(action, rng, p, 3) for _ in range(n)]
    replaced = np.array([was for _, was in draws])
    assert abs(replaced.mean() - p) < 4 * math.sqrt(p * (1 - p) / n)
    values = np.array([out[0] for out, was in draws if was])
    counts = np.bincount(values.astype(int), minlength=3) / len(values)
    np.testing.assert_allclose(counts, 1 / 3, atol=0.03)  # all three actions, equally often (1 in 3 keeps a = 1)
    assert all(out is action for out, was in draws if not was)


def test_the_discrete_perturbation_wrapper_follows_the_protocol():
    class Recorder(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.actions = []

        def step(self, action):
            self.actions.append(action)
            return self.env.step(action)

    p, seed, steps = 0.4, 3, 300
    env = PerturbDiscreteAction(Recorder(gym.make("Acrobot-v1", max_episode_steps=10_000)), p)
    env.reset(seed=seed)
    flags = [env.step(1)[4]["perturbed"] for _ in range(steps)]
    rng = np.random.default_rng([seed, 1])  # the protocol written out: one uniform draw, then one index on replacement
    expected = [int(rng.integers(3)) if rng.random() < p else 1 for _ in range(steps)]
    assert env.env.actions == expected and flags == [a != 1 or f for a, f in zip(expected, flags)]
    assert 0.3 < np.mean(flags) < 0.5
    env.reset(seed=seed)
    assert [env.step(1)[4]["perturbed"] for _ in range(steps)] == flags
    with pytest.raises(ConfigError, match="Discrete action space"):
        PerturbDiscreteAction(gym.make("Pendulum-v1"), 0.1)


def _constant_policy() -> Policy:
    """A CartPole policy whose actor ignores the state: π = (1/4, 3/4) everywhere (zero weights, logits (0, ln 3))."""
    actor = CategoricalActor(1, 4, 2, (4,), "none")
    with torch.no_grad():
        for p in actor.parameters():
            p.zero_()
        actor.net.out.bias[0, 0, 0] = torch.tensor([0.0, LN3])
    return Policy(actor.eval(), "CartPole-v1", np.zeros(0), np.zeros(0), build_config("sb3"), 2, discrete=True)


@pytest.mark.parametrize("p", [0.0, 0.5])
def test_discrete_test_episodes_score_the_executed_actions_and_the_entropy(p):
    """ln π(a|s) of each executed action — the argmax (π = 3/4), or the uniformly random action replacing it — and
    H(π(·|s)) = −(1/4 ln 1/4 + 3/4 ln 3/4) = 0.562335 at every state, recomputed by replaying the protocol."""
    episode = run_episode(policy_act(_constant_policy()), PerturbDiscreteAction(gym.make("CartPole-v1"), p), 5,
                          np.zeros(0), np.zeros(0))
    env = gym.make("CartPole-v1")
    env.reset(seed=5)
    rng = np.random.default_rng([5, 1])
    log_pi = {0: math.log(0.25), 1: math.log(0.75)}  # −1.386294, −0.287682
    values, done = [], False
    while not done:
        action = int(rng.integers(2)) if p > 0 and rng.random() < p else 1
        values.append(log_pi[action])
        _, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    assert episode[1] == len(values) and episode[3] == pytest.approx(np.mean(values), abs=1e-6)
    assert episode[4] == pytest.approx(0.562335, abs=1e-6)
    if p == 0:
        assert episode[3] == pytest.approx(-0.287682, abs=1e-6)
    else:
        assert min(values) < max(values)  # both actions were executed


# ----------------------------------------------------------------------------- the rest of the pipeline
@pytest.fixture(scope="module")
def discrete_db(tmp_path_factory):
    root = tmp_path_factory.mktemp("discrete")
    db = str(root / "d.db")
    experiment = Experiment("disc", ("CartPole-v1", "Pendulum-v1"), ("sac", "slack"), (0,), Budget("steps", 120),
                            overrides={k: v for k, v in TINY.items() if k != "checkpoint_every"}, test_episodes=3,
                            per_task={"CartPole-v1": TaskSettings(perturb_p=0.5)})
    before = torch.get_num_threads()
    with pytest.MonkeyPatch.context() as patch:  # one torch thread, as the one_torch_thread fixture does
        torch.set_num_threads(1)
        patch.setattr(torch, "set_num_threads", lambda n: None)
        summary = run_experiment(experiment, db, SweepOptions(workers=1, device="cpu", results_dir=str(root)))
    torch.set_num_threads(before)
    assert len(summary.finished) == 4, summary.failed
    return db, root


@pytest.mark.slow
def test_discrete_runs_are_stored_tested_and_reported(discrete_db):
    db, root = discrete_db
    runs = results.runs(db).set_index("task")
    assert set(runs.loc["CartPole-v1", "action_space"]) == {"discrete"} and set(runs.loc["CartPole-v1", "act_dim"]) == {2}
    assert set(runs.loc["Pendulum-v1", "action_space"]) == {"box"}
    episodes = results.episodes(db)
    cart = episodes[episodes.task == "CartPole-v1"]
    # ln π of a discrete run is Σ_a π ln π of each state: in [−ln 2, 0]; its action norm is the one-hot's 1/√2
    logged = cart.log_pi.dropna()
    assert len(logged) and ((logged >= -LN2 - 1e-6) & (logged <= 0)).all()
    np.testing.assert_allclose(cart.action_norm, 1 / math.sqrt(2))

    with pytest.raises(ConfigError, match=r"^--perturb-squash applies to continuous \(Box\) actions only, and run \d+"
                                          r" \(CartPole-v1\) has Discrete\(2\) actions"):
        run_eval(db, "disc", perturb=True, workers=1, perturb_squash="tanh")
    summary = run_eval(db, "disc", perturb=True, workers=1)
    assert len(summary.tested) == 8 and not summary.errors
    tests = results.tests(db)
    cart_tests = tests[tests.task == "CartPole-v1"]
    assert ((cart_tests.entropy >= 0) & (cart_tests.entropy <= LN2 + 1e-6)).all()
    # ln π of the argmax of two actions: π ≥ 1/2, so in [−ln 2, 0]; a perturbed step's random action may score lower
    deterministic = cart_tests[cart_tests.kind == "deterministic"]
    assert ((deterministic.log_pi >= -LN2 - 1e-6) & (deterministic.log_pi <= 0)).all()
    assert cart_tests.log_pi.notna().all() and set(cart_tests.perturb_squash) == {""}
    assert tests[tests.task == "Pendulum-v1"].entropy.isna().all()
    assert set(cart_tests[cart_tests.kind == "perturbed"].p) == {0.5}

    report = build_report(db, "disc", out_dir=root / "report", reps=50)
    names = {p.name for p in report.paths}
    assert {"fig5_action_norm.png", "fig5_entropy.png", "fig3_log_pi.png", "extra_delta.png"} <= names
    stats = (root / "report" / "stats_per_task.csv").read_text()
    assert "test_entropy,CartPole-v1" in stats and "test_entropy,Pendulum-v1" not in stats
    assert "action_norm,Pendulum-v1" in stats and "action_norm,CartPole-v1" not in stats
    assert "test_log_pi,CartPole-v1" in stats and "test_log_pi,Pendulum-v1" in stats


@pytest.mark.slow
def test_discrete_policy_tests_take_the_most_probable_action(discrete_db):
    db, _ = discrete_db
    run = results.runs(db).query("task == 'CartPole-v1' and method == 'slack'").iloc[0]
    policy = load_policy(run.policy_path)
    assert policy.discrete and policy.act_dim == 2
    env = make_env("CartPole-v1")
    obs, _ = env.reset(seed=3)
    with torch.no_grad():
        log_probs = policy.actor.log_probs(torch.as_tensor(obs, dtype=torch.float32).reshape(1, 1, -1)).reshape(-1)
    assert policy.deterministic_action(obs).tolist() == [float(log_probs.argmax())]
    assert policy.entropy(obs) == pytest.approx(-float((log_probs.exp() * log_probs).sum()), abs=1e-6)
    first = evaluate_policy(policy, 0, 2, "perturbed", 0.5, 0.2)
    assert first == evaluate_policy(load_policy(run.policy_path), 0, 2, "perturbed", 0.5, 0.2)


def test_a_resumed_discrete_run_equals_the_uninterrupted_one(tmp_path, one_torch_thread):
    config = build_config("sb3", {**TINY, "checkpoint_every": 1})
    members = (MemberSpec(1, "slack", 4), MemberSpec(2, "sac", 5))
    check_resume_equals_uninterrupted("CartPole-v1", config, members, 6, 3, tmp_path)


def test_finished_runs_registered_before_target_entropy_fraction_are_not_trained_again():
    """The stored configs of the two releases before: the last one lacked only target_entropy_fraction, the one
    before also the L2C2/CAT-soft fields and perturb_squash, and said fp32. Finished runs of both are adopted."""
    conn = connect(":memory:")
    writer = StoreWriter(conn)
    experiment = Experiment("e", ("Pendulum-v1",), ("sac",), (0, 1, 2), Budget("steps", 10))
    specs = experiment.runs()
    nu_release = ("exploration_color", "reward_scale", "critics", "n_step_entropy", "n_step", "adaterm_beta_dof",
                  "catsoft_beta_dof", "l2c2_policy_distance", "compile")  # the colour, reward scale, critics and n-step fields came later
    last_release = specs[0].resolved()
    for name in ("target_entropy_fraction", "catsoft_sigma2_init", *nu_release):
        del last_release["train"][name]
    release_before = specs[1].resolved()
    for name in ("target_entropy_fraction", "catsoft_sigma2_init", "catsoft_consolidation", "l2c2", "l2c2_sigma", "l2c2_lambda_max",
                 "l2c2_lambda_min", "l2c2_critic_scale", *nu_release):
        del release_before["train"][name]
    del release_before["test"]["perturb_squash"]
    release_before["train"]["precision"] = "fp32"
    conn.execute("INSERT INTO experiments (name, description, config, created_at, updated_at) VALUES ('e', '', '{}', 't', 't')")
    for seed, stored in ((0, last_release), (1, release_before)):
        conn.execute("INSERT INTO runs (experiment, task, method, seed, config_hash, config, package_version, status,"
                     " created_at) VALUES ('e', 'Pendulum-v1', 'sac', ?, ?, ?, '0', 'finished', 't')",
                     (seed, config_hash(stored), json.dumps(stored)))
    rows = writer.register(experiment, specs)
    assert [(r.run_id, r.status) for r in rows] == [(1, "finished"), (2, "finished"), (3, "pending")]  # seed 2 is new
    other = Experiment("e", ("CartPole-v1",), ("sac",), (0,), Budget("steps", 10),
                       overrides={"target_entropy_fraction": 0.98}).runs()[0]
    without_fraction = other.resolved()
    for name in ("target_entropy_fraction", "catsoft_sigma2_init", *nu_release):
        del without_fraction["train"][name]
    assert config_hash(without_fraction) not in other.earlier_config_hashes  # a value no earlier release could have run
