"""The replay buffer stores each observation once and still returns exact (s, a, r, s', terminated)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from slackrl.algo.buffer import Batch, ReplayBuffer, raw_bytes, ring_slots
from slackrl.errors import SlackrlError

OBS, ACT = 3, 2


def _episodes(rng: np.random.Generator, steps: int):
    """A stream of transitions with episode ends (some terminated, some truncated) and chained observations."""
    s = rng.normal(size=OBS)
    for _ in range(steps):
        s2 = rng.normal(size=OBS)
        ended = rng.random() < 0.15
        term = float(ended and rng.random() < 0.5)
        yield s, rng.uniform(-1, 1, ACT), float(rng.normal()), s2, term, ended
        s = rng.normal(size=OBS) if ended else s2  # a reset obs after an episode end


def _fill(buffer: ReplayBuffer, member: int, seed: int, steps: int) -> list[tuple]:
    added = []
    for s, a, r, s2, term, ended in _episodes(np.random.default_rng(seed), steps):
        buffer.add(np.array([member]), s[None], a[None], np.array([r]), s2[None], np.array([term]), np.array([ended]))
        added.append((s, a, r, s2, term))
    return added


def _rows(transitions: Batch) -> np.ndarray:
    """One float32 row (s, a, r, s', terminated) per stored transition, sorted: a multiset, compared exactly."""
    n = len(transitions.rew)
    rows = np.concatenate([field.numpy().reshape(n, -1) for field in transitions[:5]], 1)  # one-step: no discount
    return _sorted(rows)


def _ref_rows(added: list[tuple]) -> np.ndarray:
    """The same rows for what was added, rounded to float32 as the buffer stores them."""
    rows = [np.concatenate([np.atleast_1d(np.float32(x)) for x in t]) for t in added]
    return _sorted(np.array(rows, dtype=np.float32).reshape(len(added), OBS + ACT + 1 + OBS + 1))


def _sorted(rows: np.ndarray) -> np.ndarray:
    return rows[np.lexsort(rows.T[::-1])]


def test_transitions_are_exact_before_and_after_the_ring_wraps():
    buffer = ReplayBuffer(2, 100, OBS, ACT)
    added = _fill(buffer, 0, seed=1, steps=60)
    # every transition exactly once, s' of truncated and terminated ends included
    np.testing.assert_array_equal(_rows(buffer.transitions(0)), _ref_rows(added))
    added += _fill(buffer, 0, seed=2, steps=400)
    kept = int(buffer.size[0])
    assert 90 <= kept < buffer.slots  # about the capacity (episode ends spend a row each on a final observation)
    # the ring overwrote the oldest: what it keeps is exactly the newest `kept` transitions
    np.testing.assert_array_equal(_rows(buffer.transitions(0)), _ref_rows(added[-kept:]))
    assert int(buffer.size[1]) == 0  # the other member's ring is untouched


def test_sampling_draws_only_stored_transitions_and_stores_each_observation_once():
    buffer = ReplayBuffer(1, 200, OBS, ACT)
    added = _fill(buffer, 0, seed=3, steps=150)
    batch = buffer.sample(512, [np.random.default_rng(0)], np.array([True]))
    drawn = _rows(Batch(*(v[0] for v in batch[:5])))
    stored = _ref_rows(added)
    # each draw is exactly one of the 150 stored transitions (with replacement: repeats are expected) ...
    index = {row.tobytes(): i for i, row in enumerate(stored)}
    hits = np.bincount([index[row.tobytes()] for row in drawn], minlength=len(stored))
    # ... and the draws are uniform: 512 over 150 rows reach ~145 distinct rows and ~3.4 draws per row
    assert hits.sum() == 512 and (hits > 0).sum() >= 130 and hits.max() <= 12
    per_row = buffer.nbytes / buffer.slots
    assert per_row == (OBS + ACT + 2) * 4 + 1  # s', the 2 obs_dim of a naive layout, is not stored
    assert buffer.slots == ring_slots(200) and buffer.nbytes == raw_bytes(200, OBS, ACT)


def test_member_state_round_trip_and_an_episode_cut_by_a_checkpoint():
    buffer = ReplayBuffer(2, 100, OBS, ACT)
    added = _fill(buffer, 1, seed=4, steps=70)
    state = buffer.member_state(1)
    restored = ReplayBuffer(2, 100, OBS, ACT)
    restored.load_member_state(0, state)
    for key, value in zip(Batch._fields[:5], buffer.transitions(1)):  # the same rows in the same order
        assert torch.equal(getattr(restored.transitions(0), key), value), key
    np.testing.assert_array_equal(_rows(restored.transitions(0)), _ref_rows(added))
    # after a restore the next add starts a new episode; a cut episode's last s' survives
    s = np.ones((1, OBS))
    restored.add(np.array([0]), s, np.zeros((1, ACT)), np.zeros(1), 2 * s, np.zeros(1), np.zeros(1, bool))
    np.testing.assert_array_equal(_rows(restored.transitions(0)),
                                  _ref_rows(added + [(s[0], np.zeros(ACT), 0.0, 2 * s[0], 0.0)]))
    with pytest.raises(SlackrlError, match="rows"):
        ReplayBuffer(1, 50, OBS, ACT).load_member_state(0, state)


def test_a_ring_that_never_filled_grows_into_a_larger_one_with_the_same_rows_and_draws():
    small = ReplayBuffer(1, 100, OBS, ACT)  # a run's ring at its budget ...
    added = _fill(small, 0, seed=5, steps=80)
    large = ReplayBuffer(1, 300, OBS, ACT)  # ... continued at three times the budget
    large.load_member_state(0, small.member_state(0))
    np.testing.assert_array_equal(_rows(large.transitions(0)), _ref_rows(added))
    drawn = large.sample(64, [np.random.default_rng(9)], np.array([True]))
    for key, value in zip(Batch._fields[:5], small.sample(64, [np.random.default_rng(9)], np.array([True]))):
        assert torch.equal(getattr(drawn, key), value), key
    assert drawn.discount is None  # one-step transitions: the run's γ
    full = ReplayBuffer(1, 20, OBS, ACT)  # a ring that wrapped has lost rows a larger one would still hold
    _fill(full, 0, seed=6, steps=80)
    with pytest.raises(SlackrlError, match="rows"):
        large.load_member_state(0, full.member_state(0))


def _add_episode(buffer: ReplayBuffer, first_obs: float, rewards: list[float], terminated: bool, ends: bool) -> None:
    """One episode of member 0 with observations first_obs, first_obs + 1, ... (one number repeated over OBS)."""
    for k, r in enumerate(rewards):
        last = k == len(rewards) - 1
        buffer.add(np.array([0]), np.full((1, OBS), first_obs + k), np.full((1, ACT), first_obs + k), np.array([r]),
                   np.full((1, OBS), first_obs + k + 1), np.array([float(terminated and last)]),
                   np.array([ends and last]))


def test_n_step_transitions_by_hand_at_truncation_termination_and_the_open_episode():
    buffer = ReplayBuffer(1, 100, OBS, ACT, n_step=3, gamma=0.5)
    _add_episode(buffer, 0.0, [1, 2, 3, 4], terminated=False, ends=True)  # truncated: s_4 = 4 bootstraps
    _add_episode(buffer, 10.0, [10, 20], terminated=True, ends=True)
    _add_episode(buffer, 20.0, [5, 6], terminated=False, ends=False)  # still running
    # by hand, γ = 0.5, n = 3: s_t → (Σ γ^k r_{t+k}, s', terminated, γ^K)
    expected = {
        0: (1 + 0.5 * 2 + 0.25 * 3, 3, 0, 0.125), 1: (2 + 0.5 * 3 + 0.25 * 4, 4, 0, 0.125),
        2: (3 + 0.5 * 4, 4, 0, 0.25), 3: (4, 4, 0, 0.5),
        10: (10 + 0.5 * 20, 12, 1, 0.25), 11: (20, 12, 1, 0.5),
        20: (5 + 0.5 * 6, 22, 0, 0.25), 21: (6, 22, 0, 0.5),
    }
    batch = buffer.sample(400, [np.random.default_rng(0)], np.array([True]))
    assert batch.discount is not None
    seen = set()
    for i in range(400):
        s = float(batch.obs[0, i, 0])
        rew, next_s, term, discount = expected[int(s)]
        assert (float(batch.rew[0, i]), float(batch.next_obs[0, i, 0]), float(batch.term[0, i]),
                float(batch.discount[0, i])) == (rew, next_s, term, discount), s
        assert float(batch.act[0, i, 0]) == s  # the first step's action
        seen.add(int(s))
    assert seen == set(expected)
    # the states in between where the agent acted within the K steps, and their γ^k (zeros past K)
    between = {0: ([1, 2], [0.5, 0.25]), 1: ([2, 3], [0.5, 0.25]), 2: ([3, 0], [0.5, 0]), 3: ([0, 0], [0, 0]),
               10: ([11, 0], [0.5, 0]), 11: ([0, 0], [0, 0]), 20: ([21, 0], [0.5, 0]), 21: ([0, 0], [0, 0])}
    assert batch.between is not None and batch.between.obs.shape == (1, 400, 2, OBS)
    for i in range(400):
        states, discounts = between[int(batch.obs[0, i, 0])]
        assert batch.between.obs[0, i, :, 0].tolist() == states and batch.between.discount[0, i].tolist() == discounts


def _n_step_reference(added: list[tuple], ended: list[bool], i: int, n: int, gamma: float) -> tuple:
    """Transition i as an n-step one, walked over the list of what was added (a second way to the same numbers)."""
    ret, k = 0.0, 0
    while True:
        ret += gamma ** k * np.float32(added[i + k][2])
        k += 1
        done = added[i + k - 1][4] or ended[i + k - 1] or i + k == len(added) or k == n
        if done:
            between = [(added[i + j][0], gamma ** j) for j in range(1, k)]  # s_{t+j} and γ^j, inside the K steps
            return ret, added[i + k - 1][3], added[i + k - 1][4], gamma ** k, between


def test_n_step_transitions_match_a_walk_over_the_added_stream_after_the_ring_wraps():
    n, gamma = 4, 0.9
    buffer = ReplayBuffer(1, 100, OBS, ACT, n_step=n, gamma=gamma)
    stream = list(_episodes(np.random.default_rng(7), 500))
    for s, a, r, s2, term, end in stream:
        buffer.add(np.array([0]), s[None], a[None], np.array([r]), s2[None], np.array([term]), np.array([end]))
    added, ended = [t[:5] for t in stream], [t[5] for t in stream]
    by_action = {np.float32(t[1]).tobytes(): i for i, t in enumerate(added)}
    batch = buffer.sample(256, [np.random.default_rng(1)], np.array([True]))
    assert batch.discount is not None
    oldest_kept = len(added) - int(buffer.size[0])
    for j in range(256):
        i = by_action[batch.act[0, j].numpy().tobytes()]
        assert i >= oldest_kept  # only what the ring still holds
        ret, next_obs, term, discount, between = _n_step_reference(added, ended, i, n, gamma)
        np.testing.assert_allclose(float(batch.rew[0, j]), ret, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(batch.next_obs[0, j].numpy(), np.float32(next_obs))
        assert float(batch.term[0, j]) == term
        np.testing.assert_allclose(float(batch.discount[0, j]), discount, rtol=1e-6)
        assert batch.between is not None
        for k in range(n - 1):
            state, weight = between[k] if k < len(between) else (np.zeros(OBS), 0.0)
            np.testing.assert_array_equal(batch.between.obs[0, j, k].numpy(), np.float32(state))
            np.testing.assert_allclose(float(batch.between.discount[0, j, k]), weight, rtol=1e-6)
