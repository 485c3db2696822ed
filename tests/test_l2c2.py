"""L2C2: the neighbourhood and its weights by hand, the penalties by hand, the KLs against torch.distributions and
the squared Hellinger distances against Monte-Carlo estimates and quadrature of the squashed densities (Gaussian and
categorical), member independence of the draws, a discrete update with L2C2 by hand, and learners (Box and
discrete) with L2C2 whose members equal lone runs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from slackrl.algo.discrete import DiscreteLearner
from slackrl.algo.buffer import Batch
from slackrl.algo.l2c2 import L2C2, categorical_hellinger2, categorical_kl, gaussian_hellinger2, gaussian_kl
from slackrl.algo.nets import member_generators
from slackrl.config import build_config
from tests.test_members import _run_updates

LN3 = math.log(3.0)


def test_epsilon_width_and_weights_by_hand() -> None:
    rule = L2C2(sigma=1.0, lambda_max=1.0, lambda_min=0.1)
    assert rule.epsilon == pytest.approx(1.0 / 9.0)  # σλ_min/(λ_max − σλ_min) = 0.1/0.9
    assert rule.width == pytest.approx(1.0)  # σ + (σ − 1)ε
    u = torch.tensor([[[0.0, 0.0], [0.5, -0.2], [-1.0, 0.3]]])
    # λ = λ_max ε/(‖u‖∞ + ε): 1 at u = 0; (1/9)/(1/2 + 1/9) = 2/11; the edge ‖u‖∞ = 1 gives λ_min = 0.1
    torch.testing.assert_close(rule.weight(u), torch.tensor([[1.0, 2.0 / 11.0, 0.1]]))
    wide = L2C2(sigma=2.0, lambda_max=1.0, lambda_min=0.1)
    assert wide.epsilon == pytest.approx(0.25) and wide.width == pytest.approx(2.25)
    assert wide.weight(torch.tensor([[[2.25]]])).item() == pytest.approx(0.1)


def test_neighbours_lie_on_the_transition_box() -> None:
    obs = torch.tensor([[[0.0, 1.0]]])
    nxt = torch.tensor([[[2.0, -3.0]]])
    u = torch.tensor([[[0.5, -1.0]]])
    torch.testing.assert_close(L2C2.neighbours(obs, nxt, u), torch.tensor([[[1.0, 5.0]]]))


def test_gaussian_kl_by_hand_and_against_torch() -> None:
    # KL(N(0, 1) ‖ N(1, 2²)) = ln 2 + (1 + 1)/(2 · 4) − 1/2
    one = gaussian_kl(torch.zeros(1, 1), torch.zeros(1, 1), torch.ones(1, 1), torch.full((1, 1), math.log(2.0)))
    assert one.item() == pytest.approx(math.log(2.0) + 0.25 - 0.5, rel=1e-6)
    gen = torch.Generator().manual_seed(0)
    mp, mq = torch.randn(2, 5, 3, generator=gen), torch.randn(2, 5, 3, generator=gen)
    lp, lq = 0.5 * torch.randn(2, 5, 3, generator=gen), 0.5 * torch.randn(2, 5, 3, generator=gen)
    reference = torch.distributions.kl_divergence(torch.distributions.Normal(mp, lp.exp()),
                                                  torch.distributions.Normal(mq, lq.exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(mp, lp, mq, lq), reference, rtol=1e-5, atol=1e-6)
    assert torch.equal(gaussian_kl(mp, lp, mp, lp), torch.zeros(2, 5))


def test_penalties_by_hand() -> None:
    rule = L2C2(critic_scale=0.1)
    weight = torch.tensor([[1.0, 0.5]])
    q = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])  # (M=1, 2 critics, B=2)
    q_bar = torch.tensor([[[0.0, 2.0], [1.0, 1.0]]])
    # critic 1: (1·½·1 + 0.5·½·0)/2 = 0.25; critic 2: (1·½·4 + 0.5·½·9)/2 = 2.125; sum · 0.1
    torch.testing.assert_close(rule.critic_penalty(weight, q, q_bar), torch.tensor([0.2375]))
    mean, log_std = torch.zeros(1, 2, 1), torch.zeros(1, 2, 1)
    mean_bar, log_std_bar = torch.tensor([[[1.0], [0.0]]]), torch.tensor([[[0.0], [math.log(2.0)]]])
    # Hellinger² (the default): 1 − e^{−1/8} = 0.117503 (means 0, 1; σ = 1), 1 − √(2·1·2/(1 + 4)) = 0.105573 (σ 1, 2)
    expected = (0.117503097 + 0.5 * 0.105572809) / 2
    assert rule.policy_distance == "hellinger"
    assert rule.policy_penalty(weight, mean, log_std, mean_bar, log_std_bar).item() == pytest.approx(expected, rel=1e-6)
    # KLs: ½ (first sample), ln 2 + 1/8 − 1/2 (second); weighted mean (1 · ½ + 0.5 · KL₂)/2
    expected = (0.5 + 0.5 * (math.log(2.0) + 0.125 - 0.5)) / 2
    kl = L2C2(critic_scale=0.1, policy_distance="kl")
    assert kl.policy_penalty(weight, mean, log_std, mean_bar, log_std_bar).item() == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError, match="policy_distance"):
        L2C2(policy_distance="hellinger2")  # type: ignore[arg-type]


def test_gaussian_hellinger_by_hand_monte_carlo_and_after_squashing() -> None:
    # N(0, 1) against N(1, 2²): BC = √(2·1·2/(1 + 4)) · exp(−1/(4 · 5)) = 0.894427 · 0.951229 = 0.850805, H² = 0.149195
    one = gaussian_hellinger2(torch.zeros(1, 1), torch.zeros(1, 1), torch.ones(1, 1), torch.full((1, 1), math.log(2.0)))
    assert one.item() == pytest.approx(0.1491945, abs=1e-6)
    # Monte Carlo over three dimensions, in float64: H² = 1 − E_p[√(q(x)/p(x))]
    gen = torch.Generator().manual_seed(3)
    mp, mq = torch.tensor([0.3, -0.5, 1.0], dtype=torch.float64), torch.tensor([0.0, 0.2, 0.4], dtype=torch.float64)
    lp, lq = torch.tensor([0.0, -0.7, 0.2], dtype=torch.float64), torch.tensor([0.3, -0.2, -0.1], dtype=torch.float64)
    p, q = torch.distributions.Normal(mp, lp.exp()), torch.distributions.Normal(mq, lq.exp())
    x = mp + lp.exp() * torch.randn(400_000, 3, generator=gen, dtype=torch.float64)
    ratio = torch.exp(0.5 * (q.log_prob(x) - p.log_prob(x)).sum(-1))
    estimate, se = 1.0 - ratio.mean().item(), ratio.std().item() / math.sqrt(ratio.numel())
    exact = gaussian_hellinger2(mp, lp, mq, lq).item()
    assert abs(exact - estimate) < 4 * se and 0.2 < exact < 0.8
    # float32, the training dtype, agrees with float64; equal Gaussians are at distance 0
    assert gaussian_hellinger2(mp.float(), lp.float(), mq.float(), lq.float()).item() == pytest.approx(exact, rel=1e-5)
    assert torch.equal(gaussian_hellinger2(mp, lp, mp, lp), torch.zeros((), dtype=torch.float64))
    # a bijective squash leaves it unchanged: quadrature of √(p_a q_a) over a = tanh(u), with p_a = N(atanh a)/(1 − a²)
    a = torch.linspace(-1.0, 1.0, 2_000_001, dtype=torch.float64)[1:-1]
    u, jacobian = torch.atanh(a), 1.0 - a.square()
    pa = torch.distributions.Normal(0.0, 1.0).log_prob(u).exp() / jacobian
    qa = torch.distributions.Normal(1.0, 2.0).log_prob(u).exp() / jacobian
    squashed = 1.0 - torch.trapezoid(torch.sqrt(pa * qa), a).item()
    assert squashed == pytest.approx(one.item(), abs=1e-4)


def test_categorical_hellinger_by_hand_and_monte_carlo() -> None:
    # (1/4, 3/4) against (1/2, 1/2): 1 − (√(1/8) + √(3/8)) = 0.034074
    p, q = torch.log(torch.tensor([0.25, 0.75])), torch.log(torch.tensor([0.5, 0.5]))
    assert categorical_hellinger2(p, q).item() == pytest.approx(0.034074, abs=1e-6)
    assert categorical_hellinger2(p, p).item() == pytest.approx(0.0, abs=1e-7)
    logits = torch.randn(4, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    lp, lq = torch.log_softmax(logits, -1), torch.log_softmax(logits.flip(-1), -1)
    draws = torch.multinomial(lp.exp(), 400_000, replacement=True, generator=torch.Generator().manual_seed(4))
    ratio = torch.exp(0.5 * (lq - lp))[draws]
    estimate, se = 1.0 - ratio.mean().item(), ratio.std().item() / math.sqrt(ratio.numel())
    assert abs(categorical_hellinger2(lp, lq).item() - estimate) < 4 * se
    # the penalty: the weighted batch mean per member, (1 · 0.034074 + 0.5 · 0)/2
    weight = torch.tensor([[1.0, 0.5]])
    log_probs, log_probs_bar = torch.stack([p, q])[None], torch.stack([q, q])[None]
    assert L2C2().categorical_policy_penalty(weight, log_probs, log_probs_bar).item() == pytest.approx(0.034074 / 2, abs=1e-6)


def test_categorical_kl_and_penalty_by_hand_and_against_torch() -> None:
    # KL((1/4, 3/4) ‖ (1/2, 1/2)) = 1/4 ln(1/2) + 3/4 ln(3/2) = 0.130812
    p, q = torch.log(torch.tensor([0.25, 0.75])), torch.log(torch.tensor([0.5, 0.5]))
    assert categorical_kl(p, q).item() == pytest.approx(0.130812, abs=1e-6)
    # three actions: KL((1/2, 1/4, 1/4) ‖ (1/4, 1/2, 1/4)) = 1/2 ln 2 + 1/4 ln(1/2) = 1/4 ln 2 = 0.173287
    three = categorical_kl(torch.log(torch.tensor([0.5, 0.25, 0.25])), torch.log(torch.tensor([0.25, 0.5, 0.25])))
    assert three.item() == pytest.approx(0.173287, abs=1e-6)
    logits = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(1))
    lp, lq = torch.log_softmax(logits, -1), torch.log_softmax(logits.flip(-1), -1)
    reference = torch.distributions.kl_divergence(torch.distributions.Categorical(logits=lp),
                                                  torch.distributions.Categorical(logits=lq))
    torch.testing.assert_close(categorical_kl(lp, lq), reference, rtol=1e-5, atol=1e-6)
    # the weighted batch mean per member: (1 · 0.130812 + 0.5 · 0)/2
    weight = torch.tensor([[1.0, 0.5]])
    log_probs, log_probs_bar = torch.stack([p, q])[None], torch.stack([q, q])[None]  # (M=1, B=2, |A|=2)
    kl = L2C2(policy_distance="kl")
    assert kl.categorical_policy_penalty(weight, log_probs, log_probs_bar).item() == pytest.approx(0.130812 / 2, abs=1e-6)


class HalfwayL2C2(L2C2):
    """L2C2 whose draw is u = 1/2 everywhere: s̄ halfway from s to s', weight λ = (1/9)/(1/2 + 1/9) = 2/11."""

    def draw(self, gens, active, batch, obs_dim, device):
        return torch.full((len(gens), batch, obs_dim), 0.5, device=device)


def test_a_discrete_update_with_l2c2_matches_hand_computation() -> None:
    """Networks linear in s (one hidden layer W₁ = I, ReLU, no norm): logits (0, s₀), Q1(s, ·) = (0, s₀),
    Q2(s, ·) = (0, 2 s₀); a learning rate too small to move them within the update. One terminal transition
    s = (ln 3, 0) → s' = (−ln 3, 0), a = 1, r = 1: s̄ = (0, 0), where π = (1/2, 1/2) and Q ≡ 0."""
    config = build_config("sb3", {"hidden": [2], "norm": "none", "batch_size": 1, "lr": 1e-9, "l2c2": True,
                                   "precision": "fp32"})
    learner = DiscreteLearner(config, 2, 2, [0], ["sac"])
    learner.l2c2 = HalfwayL2C2()
    with torch.no_grad():
        for net, outs in ((learner.actor.net, ([[0.0, 1.0], [0.0, 0.0]],)),
                          (learner.critic.net, ([[0.0, 1.0], [0.0, 0.0]], [[0.0, 2.0], [0.0, 0.0]]))):
            for p in net.parameters():
                p.zero_()
            for copy, out in enumerate(outs):
                net.hidden[0].weight[0, copy] = torch.eye(2)
                net.out.weight[0, copy] = torch.tensor(out)
        learner.critic_target.load_state_dict(learner.critic.state_dict())
    batch = Batch(obs=torch.tensor([[[LN3, 0.0]]]), act=torch.tensor([[[1.0]]]), rew=torch.tensor([[1.0]]),
                  next_obs=torch.tensor([[[-LN3, 0.0]]]), term=torch.tensor([[1.0]]))
    out = learner.update(batch, np.ones(1, dtype=bool))
    weight = 2.0 / 11.0
    # critics: y = 1; Q1(s, 1) = ln 3, Q2(s, 1) = 2 ln 3, both 0 at s̄: ½(1 − ln 3)² + ½(1 − 2 ln 3)² = 0.721536, plus
    # 0.1 · λ · (½ (ln 3)² + ½ (2 ln 3)²) = 0.054861
    assert out.critic_loss.item() == pytest.approx(0.721536 + 0.054861, abs=1e-5)
    # actor: π(s) = (1/4, 3/4), min Q(s, ·) = (0, ln 3): Σ π (ln π − min Q) = −ln 4; plus λ · H²(π(s), π(s̄)) = λ · 0.034074
    assert out.actor_loss.item() == pytest.approx(-math.log(4.0) + weight * 0.034074, abs=1e-5)
    assert out.actor_loss.item() == pytest.approx(-1.380099, abs=1e-5)
    assert out.log_pi.item() == pytest.approx(-0.562335, abs=1e-6)  # Σ π ln π at s, without s̄


def test_draws_are_per_member_and_inside_the_box() -> None:
    rule = L2C2(sigma=2.0)
    gens = member_generators([3, 4, 5], 9)
    u = rule.draw(gens, np.array([True, False, True]), 64, 4, torch.device("cpu"))
    assert u.shape == (3, 64, 4) and u.abs().max().item() <= rule.width
    assert torch.equal(u[1], torch.zeros(64, 4))  # an inactive member draws nothing
    lone = rule.draw(member_generators([5], 9), np.array([True]), 64, 4, torch.device("cpu"))
    assert torch.equal(u[2], lone[0])


def test_rejects_bad_coefficients() -> None:
    for kw in (dict(sigma=0.0), dict(lambda_min=0.0), dict(lambda_max=0.1, lambda_min=0.1), dict(critic_scale=-1.0)):
        with pytest.raises(ValueError):
            L2C2(**kw)


@pytest.mark.parametrize("discrete", [False, True])
def test_learner_with_l2c2_and_cat_soft_keeps_members_independent(discrete: bool) -> None:
    config_overrides = {"hidden": [16, 16], "batch_size": 32, "l2c2": True, "target_update": "cat-soft"}
    config = build_config("paper", config_overrides)
    seeds, methods = [21, 22, 23], ["slack", "sac", "slack"]
    group, group_hist = _run_updates(config, seeds, methods, 15, discrete)
    lone, lone_hist = _run_updates(config, [seeds[2]], [methods[2]], 15, discrete)
    for g, l in zip(group_hist, lone_hist):
        for name in ("critic_loss", "actor_loss"):
            torch.testing.assert_close(getattr(g, name)[2], getattr(l, name)[0], rtol=1e-4, atol=1e-5)
    for key, value in lone.critic_target.state_dict().items():
        torch.testing.assert_close(group.critic_target.state_dict()[key][2], value[0], rtol=1e-4, atol=1e-5)
    # the penalty is really there: the same updates without L2C2 give other losses
    plain, plain_hist = _run_updates(build_config("paper", {**config_overrides, "l2c2": False}), [seeds[2]], [methods[2]], 1,
                                     discrete)
    assert not torch.allclose(plain_hist[0].critic_loss, lone_hist[0].critic_loss)
    assert not torch.allclose(plain_hist[0].actor_loss, lone_hist[0].actor_loss)
