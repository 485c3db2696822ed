"""Task lookup and environment construction (classic control, Box2D, MuJoCo, PyBullet, MinAtar, slackrl's own
tasks), and what a task declares about its tests (named conditions, episode metrics, traced signals).

Actions are Box (continuous) or Discrete; observations are Box, flattened to a vector (MinAtar's 10 × 10 × channels
boolean image too: the networks are MLPs).
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import importlib
import io
import math
import os
import types
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator

import slackrl.tasks  # noqa: F401  (registers VariableImpedance-v0)
from slackrl.conditions import TestCondition
from slackrl.config import TASK_ALIASES, resolve_task_name
from slackrl.errors import TaskError
from slackrl.records import TaskFacts


def _quiet_import(module: str) -> types.ModuleType | None:
    """Import ``module`` without its prints and warnings (PyBullet prints on import); None if it is not installed."""
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return importlib.import_module(module)
    except ImportError:
        return None


@functools.cache
def _register_pybullet() -> bool:
    """Import pybullet_envs_gymnasium once (it registers *BulletEnv-v0); False if it is not installed."""
    return _quiet_import("pybullet_envs_gymnasium") is not None


MINATAR_MAX_EPISODE_STEPS = 10_000
"""MinAtar registers its games without a time limit, and a policy that keeps the ball in Breakout never ends an
episode; slackrl truncates MinAtar episodes at this many steps (a truncation bootstraps, so learning is unchanged)."""


@functools.cache
def _register_minatar() -> bool:
    """Register MinAtar's games (MinAtar/Breakout-v1, ...) once; False if the minatar package is not installed."""
    minatar_gym = _quiet_import("minatar.gym")
    if minatar_gym is None:
        return False
    if "MinAtar/Breakout-v1" not in gym.envs.registry:
        minatar_gym.register_envs()
    return True


def _import_module_of(task: str) -> str:
    """'package.module:Env-v0' imports package.module (which registers Env-v0) and returns 'Env-v0'."""
    module, _, env_id = task.partition(":")
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise TaskError(f"task '{task}': cannot import module '{module}': {exc}") from None
    return env_id


def check_task(task: str) -> str:
    """Resolve aliases and check the task is registered; raise TaskError with a suggestion otherwise.

    Custom environments: 'package.module:Env-v0' imports the module (which must register Env-v0) first.
    """
    resolved = resolve_task_name(task)
    if ":" in resolved:
        resolved = _import_module_of(resolved)
    if "Bullet" in resolved and not _register_pybullet():
        raise TaskError(f"task '{task}' needs pybullet-envs-gymnasium: pip install pybullet pybullet-envs-gymnasium")
    if resolved.startswith("MinAtar/") and not _register_minatar():
        raise TaskError(f"task '{task}' needs minatar: pip install 'slackrl[discrete]' (or pip install minatar)")
    if resolved not in gym.envs.registry:
        raise TaskError(unknown_task_message(task))
    return resolved


def close_tasks(name: str, n: int = 3) -> list[str]:
    """Up to ``n`` registered ids and aliases close to ``name`` (an alias with its id), found without importing
    PyBullet or MinAtar (their ids count through the aliases)."""
    names = sorted(set(gym.envs.registry) | set(TASK_ALIASES) | set(TASK_ALIASES.values()))
    lowered = {c.lower(): c for c in names}
    matches = [lowered[m] for m in difflib.get_close_matches(name.lower(), list(lowered), n=n, cutoff=0.6)]
    return [f"'{m}' ({TASK_ALIASES[m]})" if m in TASK_ALIASES else f"'{m}'" for m in matches]


def unknown_task_message(task: str) -> str:
    """'unknown task 'X' (did you mean 'A' or 'B'?); `slackrl tasks` lists them'."""
    close = close_tasks(task)
    hint = ""
    if close:
        hint = f" (did you mean {close[0] if len(close) == 1 else ', '.join(close[:-1]) + ' or ' + close[-1]}?)"
    return f"unknown task '{task}'{hint}; `slackrl tasks` lists the tasks slackrl knows"


@dataclass(frozen=True)
class TaskInfo:
    """Shapes and bounds of a task's spaces."""

    task: str
    obs_dim: int
    act_dim: int
    """|A|: the action dimension of a Box, the number of actions of a Discrete space."""
    action_low: np.ndarray
    """The Box's lower bounds (empty for discrete actions)."""
    action_high: np.ndarray
    max_episode_steps: int | None
    simulator: str = "Other"
    """'MuJoCo', 'PyBullet', 'MinAtar' or 'Other', from the registered entry point."""
    discrete: bool = False
    """Whether the actions are Discrete(|A|) rather than a Box."""

    @property
    def action_space(self) -> str:
        """'discrete' or 'box'."""
        return "discrete" if self.discrete else "box"

    def facts(self) -> TaskFacts:
        """What the store records about the task."""
        return TaskFacts(self.act_dim, self.simulator, self.action_space)


def simulator_of(task: str) -> str:
    """The task class's own ``simulator`` attribute, else 'PyBullet', 'MuJoCo' or 'MinAtar' from the task's
    registered entry point, else 'Other'."""
    declared = getattr(task_class(task), "simulator", None)
    if isinstance(declared, str):
        return declared
    spec = gym.envs.registry.get(resolve_task_name(task))
    entry = spec.entry_point if spec is not None and isinstance(spec.entry_point, str) else ""
    if "pybullet" in entry or "Bullet" in task:
        return "PyBullet"
    if entry.startswith("minatar"):
        return "MinAtar"
    return "MuJoCo" if ".mujoco" in entry else "Other"


def task_class(task: str) -> type | None:
    """The environment class a registered task makes (None when its entry point is not a class, or it is unknown)."""
    spec = gym.envs.registry.get(resolve_task_name(task))
    if spec is None:
        return None
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():  # PyBullet prints on import
            warnings.simplefilter("ignore")
            creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
    except Exception:  # an entry point that does not import: make_env says why
        return None
    return creator if isinstance(creator, type) else None


@functools.lru_cache(maxsize=None)
def task_revision(task: str) -> int:
    """A task's revision (its class's ``revision``; 0 when it declares none): a task built into slackrl bumps it when
    what it observes, does or pays changes, so that runs trained before do not pass for runs of the task as it is."""
    return int(getattr(task_class(task), "revision", 0) or 0)


def task_conditions(task: str) -> dict[str, TestCondition]:
    """The named test conditions a task declares (its class's ``test_conditions``; none for most tasks)."""
    return dict(getattr(task_class(task), "test_conditions", None) or {})


def task_metrics(task: str) -> tuple[str, ...]:
    """The names of the episode metrics a task returns in ``info['metrics']`` (its class's ``episode_metrics``)."""
    return tuple(getattr(task_class(task), "episode_metrics", None) or ())


def task_trace_signals(task: str) -> tuple[str, ...]:
    """The per-step signals a task returns in ``info['trace']`` (its class's ``trace_signals``)."""
    return tuple(getattr(task_class(task), "trace_signals", None) or ())


def _make_kwargs(resolved: str) -> dict:
    """Keyword arguments of gym.make for the task: MinAtar's time limit where its registration has none."""
    spec = gym.envs.registry.get(resolved)
    if resolved.startswith("MinAtar/") and spec is not None and spec.max_episode_steps is None:
        return {"max_episode_steps": MINATAR_MAX_EPISODE_STEPS}
    return {}


def check_spaces(task: str, env: gym.Env) -> None:
    """TaskError naming the space unless the observations are a Box and the actions a Box or Discrete(n ≥ 2)."""
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box):
        raise TaskError(f"task '{task}' has a {obs_space} observation space; slackrl supports Box observations only")
    if isinstance(act_space, gym.spaces.Discrete):
        if act_space.n < 2 or act_space.start != 0:
            raise TaskError(f"task '{task}' has a {act_space} action space: expected Discrete(n) with n ≥ 2 actions"
                            " numbered from 0")
        return
    if not isinstance(act_space, gym.spaces.Box):
        raise TaskError(f"task '{task}' has a {act_space} action space; slackrl supports Box (continuous) and "
                        "Discrete action spaces")


def make_env(task: str, render_mode: str | None = None, **env_kwargs) -> gym.Env:
    """Create one environment, quietly (PyBullet prints on import and on connect); ``env_kwargs`` go to the
    task's constructor (a test condition's settings)."""
    resolved = check_task(task)
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            kwargs = _make_kwargs(resolved) | ({"render_mode": render_mode} if render_mode else {}) | env_kwargs
            env = gym.make(resolved, **kwargs)
        except Exception as exc:  # a broken install or a missing simulator: say which
            raise TaskError(f"task '{task}' could not be created: {type(exc).__name__}: {exc}") from None
    try:
        check_spaces(task, env)
    except TaskError:
        env.close()
        raise
    return env


@functools.cache
def task_info(task: str) -> TaskInfo:
    """Spaces of a task, read from one throwaway environment."""
    env = make_env(task)
    try:
        space = env.action_space
        discrete = isinstance(space, gym.spaces.Discrete)
        return TaskInfo(
            task=resolve_task_name(task),
            obs_dim=int(np.prod(env.observation_space.shape)),
            act_dim=int(space.n) if discrete else int(np.prod(space.shape)),
            action_low=np.zeros(0) if discrete else np.asarray(space.low, dtype=np.float64).reshape(-1),
            action_high=np.zeros(0) if discrete else np.asarray(space.high, dtype=np.float64).reshape(-1),
            max_episode_steps=env.spec.max_episode_steps if env.spec else None,
            simulator=simulator_of(task),
            discrete=discrete,
        )
    finally:
        env.close()


def rescale_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map an action in (−1, 1)^|A| affinely onto the Box [low, high]."""
    return low + (np.asarray(action, dtype=np.float64) + 1.0) * 0.5 * (high - low)


def env_action(action: np.ndarray, low: np.ndarray, high: np.ndarray, discrete: bool):
    """What env.step takes for a learner's action: the index of a discrete one, a Box action rescaled onto its bounds."""
    if discrete:
        return int(np.asarray(action).reshape(-1)[0])
    return rescale_action(action, low, high)


def action_norm(action: np.ndarray, act_dim: int, discrete: bool) -> float:
    """‖a‖₂/√|A| of a Box action in (−1, 1)^|A|; for a discrete action that of its one-hot code, always 1/√|A|
    (the report shows the action distribution's entropy for discrete tasks instead)."""
    if discrete:
        return 1.0 / math.sqrt(act_dim)
    return float(np.linalg.norm(action) / math.sqrt(act_dim))
