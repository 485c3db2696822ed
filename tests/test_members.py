"""Member independence: a member of a group equals the same run alone (Box and discrete actions); same seed → same
records."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from slackrl.algo.buffer import ReplayBuffer
from slackrl.algo.learner import Learner
from slackrl.config import build_config
from slackrl.experiments import Budget
from slackrl.records import EpisodeEnded, ListSink
from slackrl.train.trainer import GroupSpec, MemberSpec, train_group
from tests.helpers import ACT, OBS, fill_buffer, run_updates


@pytest.mark.parametrize("optimizer, discrete, n_step, critics", [
    ("adam", False, 1, 2), ("adaterm", False, 1, 2), ("adam", True, 1, 2), ("adam", False, 3, 2), ("adam", True, 3, 2),
    ("adam", False, 1, 3), ("adam", True, 1, 3)])
def test_member_in_group_of_four_equals_lone_run(optimizer, discrete, n_step, critics):
    config = build_config("sb3", {"hidden": [32, 32], "batch_size": 64, "optimizer": optimizer, "n_step": n_step,
                                  "critics": critics})
    seeds, methods = [11, 12, 13, 14], ["sac", "slack", "slack", "sac"]
    group, group_hist = run_updates(config, seeds, methods, 50, discrete)
    for slot in (1, 3):  # a slack member and a SAC member, each against its lone run
        lone, lone_hist = run_updates(config, [seeds[slot]], [methods[slot]], 50, discrete)
        for step, (g, alone) in enumerate(zip(group_hist, lone_hist)):
            for name in ("critic_loss", "actor_loss", "alpha_loss"):
                torch.testing.assert_close(getattr(g, name)[slot], getattr(alone, name)[0], rtol=1e-4, atol=1e-5,
                                           msg=lambda m: f"{name} at update {step}: {m}")
        for module in ("actor", "critic", "critic_target"):
            g_state, l_state = getattr(group, module).state_dict(), getattr(lone, module).state_dict()
            for key in l_state:
                torch.testing.assert_close(g_state[key][slot], l_state[key][0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(group.temperature.log_alpha[slot], lone.temperature.log_alpha[0], rtol=1e-4, atol=1e-6)
        if methods[slot] == "slack":
            torch.testing.assert_close(group_hist[-1].delta[slot], lone_hist[-1].delta[0], rtol=1e-4, atol=1e-5)
    # and members really differ from one another (the test would be vacuous otherwise)
    assert not torch.allclose(group.actor.state_dict()["net.out.weight"][0], group.actor.state_dict()["net.out.weight"][3])


def _member_snapshot(learner: Learner, m: int) -> dict[str, torch.Tensor]:
    """Copies of member m's slice of every network, target network and temperature tensor, and of the
    optimisers' and the target rule's statistics (step counts included)."""
    modules = {"actor": learner.actor, "critic": learner.critic, "critic_target": learner.critic_target,
               "temperature": learner.temperature}
    snapshot = {f"{name}.{key}": value[m].clone() for name, module in modules.items()
                for key, value in module.state_dict().items()}
    for name in ("actor_opt", "critic_opt", "temperature_opt"):
        for i, tensors in getattr(learner, name).state_dict()["state"].items():
            snapshot |= {f"{name}.{i}.{key}": value[m].clone() for key, value in tensors.items()}
    for key, tensors in learner.target_update.state_dict().items():
        snapshot |= {f"target_update.{key}.{i}": value[m].clone() for i, value in enumerate(tensors)}
    return snapshot


@pytest.mark.parametrize("optimizer,target_update", [("adam", "polyak"), ("adam", "tsoft"), ("adaterm", "tsoft")])
def test_inactive_member_does_not_move_and_the_active_one_does(optimizer, target_update):
    config = build_config("sb3", {"hidden": [16], "batch_size": 16, "optimizer": optimizer,
                                  "target_update": target_update})
    learner = Learner(config, OBS, ACT, [1, 2], ["slack", "slack"])
    buffer = ReplayBuffer(2, 100, OBS, ACT)
    fill_buffer(buffer, 0, 1, 50)
    fill_buffer(buffer, 1, 2, 50)
    both = np.array([True, True])
    for _ in range(3):  # both train for a while: every optimiser and target statistic exists
        learner.update(buffer.sample(16, learner.replay_rngs, both), both)
    before = [_member_snapshot(learner, m) for m in (0, 1)]
    active = np.array([True, False])
    for _ in range(20):  # AdaTerm treats its first gradients as outliers (v starts at ε²): its steps start tiny
        learner.update(buffer.sample(16, learner.replay_rngs, active), active)
    after = [_member_snapshot(learner, m) for m in (0, 1)]
    assert after[1].keys() == before[1].keys()
    for key, value in before[1].items():  # the frozen member: every tensor exactly as it was
        assert torch.equal(after[1][key], value), key
    # the active member against its own earlier state: actor, critics, targets, α and the Δ network all moved
    moved = {key for key, value in before[0].items() if not torch.equal(after[0][key], value)}
    for prefix in ("actor.", "critic.", "critic_target.", "temperature.log_alpha", "temperature.delta_net.",
                   "actor_opt.", "critic_opt.", "temperature_opt."):
        assert any(key.startswith(prefix) for key in moved), (prefix, sorted(moved))


@pytest.mark.parametrize("n_step", [1, 3])
def test_active_member_of_a_partly_frozen_group_trains_as_it_would_alone(n_step):
    # the masked path (a member frozen) against the every-member-active path (a lone run), for the member that trains;
    # n-step updates draw for the states in between too, and the frozen member draws nothing
    config = build_config("sb3", {"hidden": [16], "batch_size": 16, "n_step": n_step})
    group = Learner(config, OBS, ACT, [1, 2], ["slack", "sac"])
    lone = Learner(config, OBS, ACT, [1], ["slack"])
    group_buffer = ReplayBuffer(2, 100, OBS, ACT, n_step=n_step, gamma=config.gamma)
    lone_buffer = ReplayBuffer(1, 100, OBS, ACT, n_step=n_step, gamma=config.gamma)
    fill_buffer(group_buffer, 0, 1, 50)
    fill_buffer(group_buffer, 1, 2, 50)
    fill_buffer(lone_buffer, 0, 1, 50)
    for active in [np.array([True, True])] * 3 + [np.array([True, False])] * 10:
        group.update(group_buffer.sample(16, group.replay_rngs, active), active)
        lone.update(lone_buffer.sample(16, lone.replay_rngs, active[:1]), active[:1])
    for module in ("actor", "critic", "critic_target"):
        g_state, l_state = getattr(group, module).state_dict(), getattr(lone, module).state_dict()
        for key in l_state:
            torch.testing.assert_close(g_state[key][0], l_state[key][0], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(group.temperature.log_alpha[0], lone.temperature.log_alpha[0], rtol=1e-4, atol=1e-6)


def _episode_payloads(config, seed: int, tmp_path) -> list[dict]:
    sink = ListSink()
    spec = GroupSpec("Pendulum-v1", config, Budget("episodes", 3),
                     (MemberSpec(1, "slack", seed), MemberSpec(2, "sac", seed + 1)), str(tmp_path))
    train_group(spec, sink)
    return [{k: v for k, v in vars(r).items() if k != "wall_time"} | {"run": r.run_id} for r in sink.of_type(EpisodeEnded)]


@pytest.mark.slow
def test_same_seed_gives_identical_episode_records(tiny_config, tmp_path):
    first = _episode_payloads(tiny_config, 5, tmp_path)
    second = _episode_payloads(tiny_config, 5, tmp_path)
    assert len(first) == 6
    np.testing.assert_equal(first, second)  # NaN-aware equality of every field
    other = _episode_payloads(tiny_config, 6, tmp_path)
    assert [r["episode_return"] for r in other] != [r["episode_return"] for r in first]
