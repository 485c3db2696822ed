"""Environments that misbehave on purpose, for the failure-isolation tests.

Used as tasks ``'tests.fault_envs:NaNRewardPendulum-v0'`` and ``'tests.fault_envs:GatedPendulum-v0'``:
slackrl imports this module (which registers the envs) before making them. Members of a group share a
task, so a fault that should hit only one member has to depend on something per member: here, the seed
the env was reset with.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import gymnasium as gym
from gymnasium.envs.classic_control.pendulum import PendulumEnv

FAULTY_SEEDS = frozenset({13})
"""Envs reset with one of these seeds return NaN rewards after ``NAN_AFTER_STEPS`` steps."""
NAN_AFTER_STEPS = 60
"""Steps (counted from the seeded reset, across episodes) before the rewards turn NaN; > learning_starts
of the tests, so the NaN reaches the critic loss during learning."""


class NaNRewardPendulum(PendulumEnv):
    """Pendulum whose rewards become NaN after a while, only when it was seeded with a faulty seed."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.faulty = False
        self.steps_since_seed = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:  # a seeded reset decides whether this env is the faulty one
            self.faulty = seed in FAULTY_SEEDS
            self.steps_since_seed = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.steps_since_seed += 1
        if self.faulty and self.steps_since_seed > NAN_AFTER_STEPS:
            reward = float("nan")
        return obs, reward, terminated, truncated, info


GATE_ENV_VAR = "SLACKRL_TEST_GATE"
"""Path of the gate file; unset means GatedPendulum never waits."""
GATE_STEP_ENV_VAR = "SLACKRL_TEST_GATE_STEP"
"""Steps after the seeded reset at which GatedPendulum waits for the gate (default ``GATE_AFTER_STEPS``)."""
GATE_AFTER_STEPS = 100


class GatedPendulum(PendulumEnv):
    """Pendulum that, when $SLACKRL_TEST_GATE is set, stops at step $SLACKRL_TEST_GATE_STEP (default
    ``GATE_AFTER_STEPS``, counted from its seeded reset, across episodes) until that file exists, after writing
    ``<gate>.waiting`` to say it got there. This holds a training process at a known point without any timing
    assumptions; the wait changes no random stream, so results equal plain Pendulum-v1's dynamics."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.steps_since_seed = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.steps_since_seed = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.steps_since_seed += 1
        gate = os.environ.get(GATE_ENV_VAR)
        if gate and self.steps_since_seed == int(os.environ.get(GATE_STEP_ENV_VAR, GATE_AFTER_STEPS)):
            Path(f"{gate}.waiting").touch()
            while not Path(gate).exists():
                time.sleep(0.02)
        return super().step(action)


for _id, _entry in (("NaNRewardPendulum-v0", NaNRewardPendulum), ("GatedPendulum-v0", GatedPendulum)):
    if _id not in gym.envs.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=200)
