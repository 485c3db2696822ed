"""``critics``: C critics per member, each its own network; the TD target and the actor take the least of them.

The expected values come from each critic run on its own, as a plain MLP of its slice of the batched weights
(``torch.nn.functional`` layers, not the batched ``baddbmm`` forward), and from the minimum taken by hand.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from slackrl.algo.buffer import ReplayBuffer
from slackrl.algo.discrete import DiscreteLearner
from slackrl.algo.learner import Learner
from slackrl.config import build_config
from tests.helpers import ACT, N_ACTIONS, OBS, fill_buffer


def one_critic(net, m: int, c: int, x: torch.Tensor) -> torch.Tensor:
    """Critic c of member m on inputs x (B, in), through its own slice of the batched weights: (B, out)."""
    h = x
    for layer in net.hidden:
        h = F.relu(F.linear(h, layer.weight[m, c].T, layer.bias[m, c, 0]))
    return F.linear(h, net.out.weight[m, c].T, net.out.bias[m, c, 0])


def each_critic(net, x: torch.Tensor) -> torch.Tensor:
    """Every critic of every member on its inputs x (M, B, in), each run alone by :func:`one_critic`: (M, C, B, out)."""
    return torch.stack([torch.stack([one_critic(net, m, c, x[m]) for c in range(net.out.copies)])
                        for m in range(x.shape[0])])


def learner_and_batch(critics: int, precision: str, discrete: bool = False):
    """A two-member learner (SAC and slack) with ``critics`` critics, and one minibatch of synthetic transitions."""
    config = build_config("sb3", {"hidden": [8, 8], "batch_size": 16, "critics": critics, "precision": precision,
                                  "gamma": 0.9})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # bf16 on a CPU without native bf16: slow, and said so once
        learner = (DiscreteLearner(config, OBS, N_ACTIONS, [0, 1], ["sac", "slack"]) if discrete
                   else Learner(config, OBS, ACT, [0, 1], ["sac", "slack"]))
    buffer = ReplayBuffer(2, 1000, OBS, learner.action_width)
    for slot in range(2):
        fill_buffer(buffer, slot, seed=slot, discrete=discrete)
    active = np.ones(2, dtype=bool)
    return learner, buffer.sample(16, learner.replay_rngs, active), learner._update_draws(active, 16)


TOLERANCE = {"fp32": {"rtol": 1e-5, "atol": 1e-5}, "bf16": {"rtol": 0.05, "atol": 0.05}}
"""The batched forward against the plain one: float32 alike; bf16 matmuls within a few percent."""


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("critics", [1, 3])
def test_box_critics_are_separate_networks_and_target_and_actor_take_their_least(critics, precision):
    learner, batch, draws = learner_and_batch(critics, precision)
    tol = TOLERANCE[precision]
    alpha = learner.temperature.alpha() * torch.tensor([1.0, 3.0])
    x = torch.cat([batch.obs, batch.act], -1)
    q = each_critic(learner.critic.net, x).squeeze(-1)  # (M, C, B)
    torch.testing.assert_close(learner.critic(batch.obs, batch.act), q, **tol)
    assert critics == 1 or not torch.allclose(q[:, 0], q[:, 1])  # distinct initialisations: the minimum matters
    with torch.no_grad():
        next_act, next_log_pi = learner.actor.sample(batch.next_obs, draws[0])
        next_x = torch.cat([batch.next_obs, next_act], -1)
        least_next = each_critic(learner.critic_target.net, next_x).squeeze(-1).min(1).values
    expected_y = batch.rew + 0.9 * (1 - batch.term) * (least_next - alpha[:, None] * next_log_pi)
    y = learner.soft_target(batch, alpha, draws)
    torch.testing.assert_close(y, expected_y, **tol)
    critic_loss, _, _ = learner.critic_loss(batch, alpha, draws)
    expected_loss = sum((0.5 * (q[:, c] - y).pow(2)).mean(-1) for c in range(critics))  # each critic's own TD error
    torch.testing.assert_close(critic_loss, expected_loss, **tol)
    actor_loss, log_pi = learner.actor_loss(batch.obs, None, None, alpha, draws)
    new_act, _ = learner.actor.sample(batch.obs, draws[-1])
    new_x = torch.cat([batch.obs, new_act], -1)
    least = each_critic(learner.critic.net, new_x).squeeze(-1).min(1).values
    torch.testing.assert_close(actor_loss, (alpha[:, None] * log_pi - least).mean(-1), **tol)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_discrete_critics_target_takes_the_least_per_action(precision):
    """y = r + γ (1 − d) Σ_a π(a|s') [min_i Q̄_i(s', a) − α ln π(a|s')] with three critics, each run alone."""
    learner, batch, draws = learner_and_batch(3, precision, discrete=True)
    alpha = learner.temperature.alpha()
    with torch.no_grad():
        least = each_critic(learner.critic_target.net, batch.next_obs).min(1).values  # (M, B, |A|)
        log_probs = learner.actor.log_probs(batch.next_obs)
    soft_value = (log_probs.exp() * (least - alpha[:, None, None] * log_probs)).sum(-1)
    expected = batch.rew + 0.9 * (1 - batch.term) * soft_value
    torch.testing.assert_close(learner.soft_target(batch, alpha, draws), expected, **TOLERANCE[precision])
    stored = learner.critic_at_stored(batch.obs, batch.act)
    index = batch.act.long()[..., 0]
    every = each_critic(learner.critic.net, batch.obs)  # (M, C, B, |A|)
    by_hand = torch.stack([every[m][:, torch.arange(16), index[m]] for m in range(2)])
    torch.testing.assert_close(stored, by_hand, **TOLERANCE[precision])


def test_more_critics_give_a_lower_target_from_the_same_first_two():
    """The minimum over four critics is never above that over the first two of them, and below it somewhere."""
    learner, batch, draws = learner_and_batch(4, "fp32")
    alpha = learner.temperature.alpha()
    with torch.no_grad():
        next_act, _ = learner.actor.sample(batch.next_obs, draws[0])
        all_q = learner.critic_target(batch.next_obs, next_act)
    four, two = all_q.min(1).values, all_q[:, :2].min(1).values
    assert (four <= two).all() and (four < two).any()
    y = learner.soft_target(batch, alpha, draws)
    learner.critic_target.net.out.bias.data[:, 2:] += 1e3  # the last two can no longer be the least
    torch.testing.assert_close(learner.soft_target(batch, alpha, draws) - y,
                               0.9 * (1 - batch.term) * (two - four))


def test_a_resumed_run_with_four_critics_equals_the_uninterrupted_one(tiny_config, tmp_path, one_torch_thread):
    """The checkpoint holds every critic and its optimiser state: a resumed run trains on as the uninterrupted one."""
    import dataclasses

    from slackrl.train.trainer import MemberSpec
    from tests.resume_check import check_resume_equals_uninterrupted

    config = dataclasses.replace(tiny_config, critics=4, checkpoint_every=1, precision="fp32")
    check_resume_equals_uninterrupted("Pendulum-v1", config, (MemberSpec(1, "slack", 4), MemberSpec(2, "sac", 5)),
                                      3, 1, tmp_path)


def test_the_number_of_critics_is_checked():
    from slackrl.errors import ConfigError

    for bad in (0, 65):
        with pytest.raises(ConfigError, match="critics"):
            build_config("sb3", {"critics": bad})
