"""The perturbed test as a gymnasium wrapper, so any policy (slackrl's, an SB3 model, a CleanRL actor) is tested
under the protocol ``slackrl eval --perturb`` uses.

>>> env = PerturbAction(gym.make("Hopper-v4"), p=0.05, amplitude=0.2)     # doctest: +SKIP
>>> obs, _ = env.reset(seed=0)                                            # doctest: +SKIP
>>> obs, reward, terminated, truncated, info = env.step(model.predict(obs, deterministic=True)[0])  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np

from slackrl.errors import ConfigError

NoiseMap = Callable[[np.ndarray], np.ndarray]
"""Maps Gaussian noise onto (−1, 1)."""
NOISE_MAPS = ("tanh", "squareplus")


def noise_map(squash: str = "tanh", b: float = 1.0) -> NoiseMap:
    """tanh, or the squareplus-based map n/√(n² + b) (the paper's algebraic squash, with its b)."""
    if squash == "tanh":
        return np.tanh
    if squash == "squareplus":
        return lambda n: n / np.sqrt(n * n + b)
    raise ConfigError(f"perturbation squash {squash!r}: expected one of {', '.join(NOISE_MAPS)}")


def perturb(action: np.ndarray, rng: np.random.Generator, p: float, amplitude: float,
            squash: NoiseMap = np.tanh) -> tuple[np.ndarray, bool]:
    """With probability p return amplitude·squash(N(0, I)) instead of ``action``; also whether it was replaced."""
    if p > 0 and rng.random() < p:
        return amplitude * squash(rng.standard_normal(action.shape)), True
    return action, False


def perturb_discrete(action: np.ndarray, rng: np.random.Generator, p: float, n_actions: int) -> tuple[np.ndarray, bool]:
    """With probability p return a uniformly random action index (of ``n_actions``, as [index]) instead of ``action``."""
    if p > 0 and rng.random() < p:
        return np.array([float(rng.integers(n_actions))]), True
    return action, False


class _Perturbation(gym.ActionWrapper):
    """What both perturbed tests share: the rate p, the perturbation stream reseeded by ``reset(seed=s)``
    (``default_rng([s, 1])``), and ``perturbed``/``noise`` describing the last step, which ``info['perturbed']``
    repeats."""

    def __init__(self, env: gym.Env, p: float, seed: int | None) -> None:
        super().__init__(env)
        if not 0 <= p <= 1:
            raise ConfigError(f"perturbation p = {p!r} is out of range: expected a number in [0, 1]")
        self.p = float(p)
        self._rng = np.random.default_rng(seed)
        self.perturbed = False
        self.noise: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng([seed, 1])
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, "perturbed": self.perturbed}


class PerturbAction(_Perturbation):
    """At each step, with probability ``p``, replace the agent's action by Gaussian noise squashed into
    [−amplitude, amplitude] in the (−1, 1) units of the action box (a = amplitude·f(n), n ~ N(0, I), f = tanh or
    ``squash = "squareplus"``'s n/√(n² + b)), mapped affinely onto the box (so 0 is its centre).

    ``reset(seed=s)`` reseeds the perturbation stream from s as well (``default_rng([s, 1])``), so seeded
    episodes reproduce; ``perturbed`` and ``noise`` (in (−1, 1) units, or None) describe the last step, which
    ``info['perturbed']`` repeats.
    """

    def __init__(self, env: gym.Env, p: float, amplitude: float = 0.2, seed: int | None = None,
                 squash: str = "tanh", squash_b: float = 1.0) -> None:
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ConfigError("PerturbAction needs a Box action space (continuous control)")
        super().__init__(env, p, seed)
        if not 0 <= amplitude <= 1:
            raise ConfigError(f"perturbation amplitude = {amplitude!r} is out of range: expected a number in [0, 1]")
        self.amplitude = float(amplitude)
        self._squash = noise_map(squash, squash_b)
        self._low = np.asarray(env.action_space.low, dtype=np.float64)
        self._high = np.asarray(env.action_space.high, dtype=np.float64)

    def action(self, action):
        noise, self.perturbed = perturb(np.zeros(self.action_space.shape), self._rng, self.p, self.amplitude,
                                        self._squash)
        self.noise = noise if self.perturbed else None
        if not self.perturbed:
            return action
        return self._low + (noise + 1.0) * 0.5 * (self._high - self._low)


class PerturbDiscreteAction(_Perturbation):
    """The perturbed test for a Discrete(n) action space: at each step, with probability ``p``, the agent's action is
    replaced by one drawn uniformly from all n (the amplitude of the Box protocol does not apply).

    Seeding, ``perturbed`` and ``noise`` (here the random action's index as [index], or None) and
    ``info['perturbed']`` are as for :class:`PerturbAction`.
    """

    def __init__(self, env: gym.Env, p: float, seed: int | None = None) -> None:
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ConfigError("PerturbDiscreteAction needs a Discrete action space")
        super().__init__(env, p, seed)

    def action(self, action):
        noise, self.perturbed = perturb_discrete(np.zeros(1), self._rng, self.p, int(self.action_space.n))
        self.noise = noise if self.perturbed else None
        return int(noise[0]) if self.perturbed else action
