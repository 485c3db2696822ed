"""The algorithm's math on hand-computed cases, finite differences and autograd."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from slackrl.algo.learner import td_target
from slackrl.algo.nets import Actor, BatchedRMSNorm, DeltaNet, member_generators
from slackrl.algo.squash import SquareplusSquash, TanhSquash
from slackrl.algo.temperature import AutoTemperature, SlackTemperature, delta_bar, delta_loss


def test_delta_bar_continuous_and_discrete():
    # |A| = 3, H* = −3: 3 ln 2 + 3
    assert delta_bar(3, -3.0) == pytest.approx(3 * math.log(2) + 3)
    # discrete, |A| = 4, H* = 0.98 ln 4: ln 4 − 0.98 ln 4 = 0.02 ln 4
    assert delta_bar(4, 0.98 * math.log(4), discrete=True) == pytest.approx(0.02 * math.log(4))
    assert delta_bar(2, 2.0) < 0  # H* above the uniform entropy: rejected by the config checks


@pytest.mark.parametrize("squash", [TanhSquash(), SquareplusSquash(1.0), SquareplusSquash(4.0)])
def test_delta_stays_in_its_bounds(squash):
    net = DeltaNet(2, 3, [16], "none", squash)
    net.reset_parameters(member_generators([0, 1], 9))
    with torch.no_grad():
        for layer in [*net.net.hidden, net.net.out]:
            layer.weight.mul_(50.0)  # push z far into both tails
    obs = torch.randn(2, 500, 3) * 10
    bound = torch.tensor([delta_bar(3, -3.0), delta_bar(3, -1.0)])
    delta = net(obs, bound)
    assert delta.shape == (2, 500)
    assert (delta >= 0).all() and (delta <= bound[:, None]).all()
    assert delta.min() < 0.05 * bound.min() and delta.max() > 0.95 * bound.max()  # both tails reached


def test_delta_loss_branches_and_gradient_signs():
    h_star, eps, alpha = -3.0, 0.15, torch.tensor(0.5)
    # e = ln π + H* + Δ; case 1: e = 2.0 > ε → |e|, gradient wrt Δ is +1 (Δ shrinks toward the equality)
    delta = torch.tensor([1.0], requires_grad=True)
    loss = delta_loss(torch.tensor([4.0]), delta, h_star, eps, alpha)
    assert loss.item() == pytest.approx(2.0)
    loss.sum().backward()
    assert delta.grad.item() == pytest.approx(1.0)
    # case 2: e = −1.0 < −ε → |e|, gradient −1 (Δ grows to satisfy the constraint)
    delta = torch.tensor([1.0], requires_grad=True)
    loss = delta_loss(torch.tensor([1.0]), delta, h_star, eps, alpha)
    assert loss.item() == pytest.approx(1.0)
    loss.sum().backward()
    assert delta.grad.item() == pytest.approx(-1.0)
    # case 3: |e| = 0.1 ≤ ε → α Δ, gradient +α (shrink the slack)
    delta = torch.tensor([1.0], requires_grad=True)
    loss = delta_loss(torch.tensor([2.1]), delta, h_star, eps, alpha)
    assert loss.item() == pytest.approx(0.5 * 1.0)
    loss.sum().backward()
    assert delta.grad.item() == pytest.approx(0.5)


def test_delta_loss_literal_switch_reads_delta():
    # 'delta' switch: Δ = 0.1 ≤ ε → α Δ even though the error is large
    loss = delta_loss(torch.tensor([10.0]), torch.tensor([0.1]), -3.0, 0.15, torch.tensor(2.0), switch="delta")
    assert loss.item() == pytest.approx(0.2)
    # Δ = 1 > ε → |e| = |10 − 3 + 1|
    loss = delta_loss(torch.tensor([10.0]), torch.tensor([1.0]), -3.0, 0.15, torch.tensor(2.0), switch="delta")
    assert loss.item() == pytest.approx(8.0)


def _alpha_after_step(temp, log_pi: float) -> float:
    opt = torch.optim.SGD(temp.parameters(), lr=0.1)
    obs = torch.zeros(1, 8, 3)
    losses = temp.losses(obs, torch.full((1, 8), log_pi))
    opt.zero_grad()
    losses.objective.sum().backward()
    opt.step()
    return temp.alpha().item()


def test_sac_alpha_rises_when_log_pi_above_minus_target_and_falls_otherwise():
    # H* = −3, so SAC pins mean ln π at −H* = 3
    assert _alpha_after_step(AutoTemperature(1, -3.0), 4.0) > 1.0
    assert _alpha_after_step(AutoTemperature(1, -3.0), 2.0) < 1.0
    # the gradient is exact: d/dα̃ of −α̃ (ln π + H*) = −(4 − 3) → α̃ = 0 + 0.1
    assert _alpha_after_step(AutoTemperature(1, -3.0), 4.0) == pytest.approx(math.exp(0.1))


def _slack_temperature(delta_value: float) -> SlackTemperature:
    temp = SlackTemperature(1, 3, 3, -3.0, 1.0, 0.15, "error", [8], "none", TanhSquash(), torch.tensor([True]))
    with torch.no_grad():  # make Δ(s) a known constant: zero weights, bias giving b(z) = Δ / Δ̄
        for layer in [*temp.delta_net.net.hidden, temp.delta_net.net.out]:
            layer.weight.zero_()
            layer.bias.zero_()
        frac = delta_value / temp.delta_bar.item()
        temp.delta_net.net.out.bias.fill_(math.log(frac / (1 - frac)))
    return temp


def test_slack_alpha_tracks_target_plus_delta():
    # Δ = 1: the target becomes ln π = −(H* + Δ) = 2; ln π = 2.5 is above it → α rises, 1.5 below → α falls
    assert _alpha_after_step(_slack_temperature(1.0), 2.5) > 1.0
    assert _alpha_after_step(_slack_temperature(1.0), 1.5) < 1.0
    # SAC would have lowered α at ln π = 2.5 (below its pin at 3): the slack changes the direction
    assert _alpha_after_step(AutoTemperature(1, -3.0), 2.5) < 1.0


@pytest.mark.parametrize("squash", [TanhSquash(), SquareplusSquash(1.0), SquareplusSquash(0.5)])
def test_log_density_matches_numerical_change_of_variables(squash):
    """ln π(a) = ln N(u) − Σ ln|da/du|, checked against a finite-difference Jacobian of the squash."""
    torch.manual_seed(0)
    actor = Actor(1, 2, 3, [16], "none", squash)
    actor.reset_parameters(member_generators([0], 1))
    obs = torch.randn(1, 5, 2, dtype=torch.float64)
    actor.double()
    noise = torch.randn(1, 5, 3, dtype=torch.float64)
    action, log_pi = actor.sample(obs, noise)
    mean, log_std = actor.distribution(obs)
    u = mean + log_std.exp() * noise
    h = 1e-6
    jac = (squash(u + h) - squash(u - h)) / (2 * h)  # elementwise map: the Jacobian is diagonal
    normal = torch.distributions.Normal(mean, log_std.exp())
    expected = normal.log_prob(u).sum(-1) - torch.log(jac.abs()).sum(-1)
    torch.testing.assert_close(log_pi, expected, rtol=1e-6, atol=1e-6)
    assert (action.abs() < 1).all()


def test_squareplus_squash_is_twice_the_squareplus_slope_minus_one():
    b = 2.0
    u = torch.linspace(-5, 5, 11, dtype=torch.float64, requires_grad=True)
    squareplus = 0.5 * (u + torch.sqrt(u * u + b))  # Barron 2021's definition
    (slope,) = torch.autograd.grad(squareplus.sum(), u)
    squash = SquareplusSquash(b)
    torch.testing.assert_close(squash(u.detach()), 2 * slope - 1)
    # ln|da/du| against autograd's derivative of the squash itself
    x = u.detach().clone().requires_grad_(True)
    (da_du,) = torch.autograd.grad(squash(x).sum(), x)
    torch.testing.assert_close(squash.log_abs_det(u.detach()), torch.log(da_du))
    # by hand at u = 1, b = 2: a = 1/√3 = 0.5773502692; da/du = b/(u² + b)^1.5 = 2/3^1.5 = 0.3849001795,
    # whose log is −0.9547712524; Δ's bound b(z) at z = 1 is (1 + 1/√3)/2 = 0.7886751346
    one = torch.tensor([1.0], dtype=torch.float64)
    assert squash(one).item() == pytest.approx(0.5773502692, rel=1e-9)
    assert squash.log_abs_det(one).item() == pytest.approx(-0.9547712524, rel=1e-9)
    assert squash.unit_interval(one).item() == pytest.approx(0.7886751346, rel=1e-9)


def test_batched_rmsnorm_equals_torch_rmsnorm_per_member():
    norm = BatchedRMSNorm(3, 2, 8)
    with torch.no_grad():
        norm.weight.copy_(torch.rand(3, 2, 1, 8) + 0.5)
    x = torch.randn(3, 2, 5, 8)
    out = norm(x.reshape(6, 5, 8)).view(3, 2, 5, 8)
    for m in range(3):
        for c in range(2):
            ref = torch.nn.RMSNorm(8, eps=norm.eps)
            with torch.no_grad():
                ref.weight.copy_(norm.weight[m, c, 0])
            torch.testing.assert_close(out[m, c], ref(x[m, c]))


def test_td_target_truncation_bootstraps_termination_does_not():
    rew = torch.tensor([[1.0, 1.0]])
    next_q = torch.tensor([[10.0, 10.0]])
    next_log_pi = torch.tensor([[2.0, 2.0]])
    alpha = torch.tensor([0.5])
    y = td_target(rew, torch.tensor([[0.0, 1.0]]), next_q, next_log_pi, alpha, 0.9)
    # not terminated (a truncation is stored as 0): 1 + 0.9 (10 − 0.5·2) = 9.1; terminated: 1
    torch.testing.assert_close(y, torch.tensor([[9.1, 1.0]]))
    # n-step transitions bring their own discount γ^K: 1 + 0.729 (10 − 0.5·2) = 7.561 for K = 3, 1 + 0.81·9 = 8.29
    y = td_target(rew, torch.tensor([[0.0, 0.0]]), next_q, next_log_pi, alpha, torch.tensor([[0.729, 0.81]]))
    torch.testing.assert_close(y, torch.tensor([[7.561, 8.29]]))


def test_trainer_stores_truncation_as_not_terminal_and_termination_as_terminal(tiny_config, tmp_path):
    import dataclasses

    from slackrl.experiments import Budget
    from slackrl.records import EpisodeEnded, ListSink
    from slackrl.train.trainer import GroupSpec, GroupTrainer, MemberSpec

    config = dataclasses.replace(tiny_config, learning_starts=10_000)  # no updates: just the rollout
    # Pendulum only ever truncates (200 steps)
    sink = ListSink()
    trainer = GroupTrainer(GroupSpec("Pendulum-v1", config, Budget("steps", 400), (MemberSpec(1, "sac", 0),), str(tmp_path)), sink)
    trainer.run()
    assert int(trainer.buffer.size[0]) == 400 and float(trainer.buffer.transitions(0).term.sum()) == 0.0
    assert [r.length for r in sink.of_type(EpisodeEnded)] == [200, 200]
    # Hopper under random actions falls over: terminations are stored as terminal, at episode ends only
    sink = ListSink()
    trainer = GroupTrainer(GroupSpec("Hopper-v4", config, Budget("episodes", 3), (MemberSpec(1, "sac", 0),), str(tmp_path)), sink)
    trainer.run()
    lengths = [r.length for r in sink.of_type(EpisodeEnded)]
    ends = np.cumsum(lengths) - 1
    term = trainer.buffer.transitions(0).term.numpy()
    assert len(term) == sum(lengths)
    assert term.sum() == 3 and set(np.flatnonzero(term)) == set(ends)


def test_the_critics_learn_from_scaled_rewards_and_the_return_is_reported_unscaled(tiny_config, tmp_path):
    import dataclasses

    from slackrl.experiments import Budget
    from slackrl.records import EpisodeEnded, ListSink
    from slackrl.train.trainer import GroupSpec, GroupTrainer, MemberSpec

    config = dataclasses.replace(tiny_config, learning_starts=10_000, reward_scale=10.0)  # random actions only
    sink = ListSink()
    trainer = GroupTrainer(GroupSpec("Pendulum-v1", config, Budget("steps", 200), (MemberSpec(1, "sac", 0),), str(tmp_path)), sink)
    trainer.run()
    stored = trainer.buffer.transitions(0)
    obs, act = stored.obs.numpy().astype(np.float64), stored.act.numpy().astype(np.float64).reshape(-1)
    # Pendulum's cost of each step, from the state it started in and the torque (2 N m per unit of action)
    cost = np.arctan2(obs[:, 1], obs[:, 0]) ** 2 + 0.1 * obs[:, 2] ** 2 + 0.001 * (2.0 * act) ** 2
    np.testing.assert_allclose(stored.rew.numpy(), -10.0 * cost, rtol=1e-4, atol=1e-5)
    (episode,) = sink.of_type(EpisodeEnded)
    assert episode.episode_return == pytest.approx(-cost.sum(), rel=1e-4)


def test_a_run_with_n_step_targets_trains_on_n_step_transitions(tiny_config, tmp_path):
    import dataclasses

    from slackrl.experiments import Budget
    from slackrl.records import EpisodeEnded, ListSink
    from slackrl.train.trainer import GroupSpec, GroupTrainer, MemberSpec

    config = dataclasses.replace(tiny_config, n_step=5, gamma=0.9, learning_starts=300)
    sink = ListSink()
    trainer = GroupTrainer(GroupSpec("Pendulum-v1", config, Budget("steps", 400), (MemberSpec(1, "sac", 0),), str(tmp_path)), sink)
    trainer.run()
    batch = trainer.buffer.sample(256, [np.random.default_rng(0)], np.ones(1, dtype=bool))
    assert batch.discount is not None
    steps = np.log(batch.discount.numpy().ravel().astype(np.float64)) / np.log(0.9)  # K of each transition
    # Pendulum's episodes are 200 steps: K = 5 but for the 4 steps before the end of an episode or of the stream
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-5)
    assert set(np.round(steps).astype(int)) <= {1, 2, 3, 4, 5} and (np.round(steps) == 5).mean() > 0.9
    episodes = sink.of_type(EpisodeEnded)
    assert len(episodes) == 2 and np.isfinite(episodes[1].critic_loss)  # the second episode's 100 updates


def test_a_resumed_n_step_run_equals_the_uninterrupted_one(tiny_config, tmp_path, one_torch_thread):
    """The n-step update draws ε for the states in between from each member's update stream: a run resumed from its
    checkpoint draws what the uninterrupted one drew (the episodes before the checkpoint fill the ring it reads)."""
    import dataclasses

    from slackrl.train.trainer import MemberSpec
    from tests.resume_check import check_resume_equals_uninterrupted

    config = dataclasses.replace(tiny_config, n_step=4, checkpoint_every=1, precision="fp32")
    members = (MemberSpec(1, "slack", 4), MemberSpec(2, "sac", 5))
    check_resume_equals_uninterrupted("Pendulum-v1", config, members, 3, 1, tmp_path)


def test_a_continuous_n_step_target_rates_each_state_in_between_with_its_own_draw():
    """The batched target (states in between flattened into one pass) against the same target built one state at a
    time: r̂ − α Σ_k γ^k ln π(ã_k|s_{t+k}) + γ^K (1 − terminated) (min_i Q̄_i(s', a') − α ln π(a'|s')); and without
    the bonuses in between (n_step_entropy off), eq. (5)'s form with the n-step r̂ and γ^K."""
    import dataclasses

    from slackrl.algo.buffer import ReplayBuffer
    from slackrl.algo.learner import Learner
    from slackrl.config import build_config
    from tests.helpers import ACT, OBS, fill_buffer

    config = build_config("sb3", {"hidden": [8], "batch_size": 16, "n_step": 3, "gamma": 0.9, "precision": "fp32"})
    learner = Learner(config, OBS, ACT, [0, 1], ["sac", "slack"])
    buffer = ReplayBuffer(2, 1000, OBS, ACT, n_step=3, gamma=0.9)
    for slot in range(2):
        fill_buffer(buffer, slot, seed=slot)
    active = np.ones(2, dtype=bool)
    batch = buffer.sample(16, learner.replay_rngs, active)
    assert batch.between is not None and batch.discount is not None
    assert (batch.between.discount > 0).any() and (batch.between.discount == 0).any()  # ends inside some windows
    alpha = learner.temperature.alpha() * torch.tensor([1.0, 3.0])  # members of different temperatures
    draws = learner._update_draws(active, 16)
    y = learner.soft_target(batch, alpha, draws)
    expected = batch.rew.clone()
    noise = draws[-2].view(2, 16, 2, ACT)  # ε of state k of transition b
    with torch.no_grad():
        for k in range(2):
            _, log_pi = learner.actor.sample(batch.between.obs[:, :, k], noise[:, :, k])
            expected -= alpha[:, None] * batch.between.discount[:, :, k] * log_pi
        next_act, next_log_pi = learner.actor.sample(batch.next_obs, draws[0])
        next_q = learner.critic_target(batch.next_obs, next_act).min(dim=1).values
    expected += batch.discount * (1 - batch.term) * (next_q - alpha[:, None] * next_log_pi)
    torch.testing.assert_close(y, expected)
    one_bonus_in_n = td_target(batch.rew, batch.term, next_q, next_log_pi, alpha, batch.discount)
    assert not torch.allclose(y, one_bonus_in_n)
    # n_step_entropy off: the buffer gathers no states in between, nothing more is drawn, the bootstrap's bonus only
    without = Learner(dataclasses.replace(config, n_step_entropy=False), OBS, ACT, [0, 1], ["sac", "slack"])
    plain = ReplayBuffer(2, 1000, OBS, ACT, n_step=3, gamma=0.9, states_between=False)
    for slot in range(2):
        fill_buffer(plain, slot, seed=slot)
    plain_batch = plain.sample(16, without.replay_rngs, active)
    assert plain_batch.between is None and torch.equal(plain_batch.rew, batch.rew)
    plain_draws = without._update_draws(active, 16)
    assert len(plain_draws) == len(draws) - 1 and torch.equal(plain_draws[0], draws[0])
    torch.testing.assert_close(without.soft_target(plain_batch, alpha, plain_draws), one_bonus_in_n)


def test_rms_normalise_gradient_matches_finite_differences():
    """The hand-written CPU backward of RMSNorm (with a gain after it) against central differences, in float64."""
    from slackrl.algo.nets import rms_normalise

    x = (torch.randn(4, 3, 6, dtype=torch.float64) * 3.0).requires_grad_()
    gain = (torch.rand(4, 1, 6, dtype=torch.float64) + 0.5).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, gain: rms_normalise(x, 1e-6) * gain, (x, gain))


def test_fused_rmsnorm_relu_matches_the_unfused_layers_and_finite_differences():
    """relu(RMSNorm(x) · gain) in one function: the unfused forward's numbers, and central differences (float64)."""
    from slackrl.algo.nets import _RMSNormReLUCPU

    norm = BatchedRMSNorm(2, 3, 8)
    with torch.no_grad():
        norm.weight.copy_(torch.rand(2, 3, 1, 8) + 0.5)
    x = torch.randn(6, 5, 8)
    assert torch.equal(norm.relu(x), torch.relu(norm(x)))
    x64 = (torch.randn(4, 3, 6, dtype=torch.float64) * 2.0).requires_grad_()
    gain = (torch.rand(4, 1, 6, dtype=torch.float64) + 0.5).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, gain: _RMSNormReLUCPU.apply(x, gain, 1e-6), (x64, gain))


def test_fused_rmsnorm_relu_takes_bf16_activations_in_float32():
    """bf16 activations (precision "bf16") go through the fused function upcast: the float32 layers' numbers on the
    upcast input, where the unfused bf16 layers round x̂ to bf16 first (within one bf16 rounding, 2⁻⁸, of them);
    the gradient reaches the bf16 input as bf16."""
    norm = BatchedRMSNorm(2, 3, 8)
    with torch.no_grad():
        norm.weight.copy_(torch.rand(2, 3, 1, 8) + 0.5)
    x = torch.randn(6, 5, 8).to(torch.bfloat16).requires_grad_()
    fused = norm.relu(x)
    assert fused.dtype == torch.float32
    x32 = x.detach().float().requires_grad_()
    reference = torch.relu(norm(x32))
    assert torch.equal(fused, reference)
    unfused_bf16 = torch.relu(norm(x.detach()))
    assert torch.allclose(fused, unfused_bf16, rtol=2.0**-8, atol=0.0)
    upstream = torch.randn_like(fused)
    fused.backward(upstream)
    reference.backward(upstream)
    assert x.grad.dtype == torch.bfloat16 and torch.equal(x.grad, x32.grad.to(torch.bfloat16))
