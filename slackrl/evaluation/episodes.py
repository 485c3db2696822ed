"""Testing trained policies: deterministic episodes (a = squash(μ), or argmax_a π(a|s) for discrete actions),
perturbed ones, and the named test conditions a task declares (its environment made with the condition's keyword
arguments).

Tests are seeded from the run's seed and the episode index, so they reproduce exactly. A perturbed test wraps
the environment in :class:`slackrl.evaluation.wrappers.PerturbAction`: with probability p per step the policy's action is
replaced by Gaussian noise squashed into [−amplitude, amplitude], a = amplitude · f(n), n ~ N(0, I), with f the
run's own squash (tanh, or the squareplus-based map the paper describes before "transformed within [−0.2, 0.2]")
unless the test asks for the other. For discrete actions :class:`slackrl.evaluation.wrappers.PerturbDiscreteAction` replaces
it by a uniformly random action instead (no noise, so no squash). The policy is any map from an observation to an
action in (−1, 1)^|A| (slackrl's own, or an imported SB3 actor), or to an action index as a one-element array;
slackrl's own also scores every executed action under the learned policy, ln π(a|s) (Table I's log-likelihood), and
a discrete one gives the entropy of π(·|s) at each visited state. A baseline condition has no policy: the task's
neutral action (zero in (−1, 1)^|A|) is taken at every step. Every episode also records the episode metrics the
task returns in ``info['metrics']`` at its end; a traced episode keeps the per-step signals of ``info['trace']``.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Sequence

import gymnasium as gym
import numpy as np
import torch

from slackrl.algo.discrete import expected_log_pi
from slackrl.errors import ConfigError, SlackrlError
from slackrl.evaluation.wrappers import PerturbAction, PerturbDiscreteAction, perturb, perturb_discrete  # noqa: F401 - the rules, re-exported
from slackrl.records import Sink, TestFailed, TestSetDone
from slackrl.train.envs import action_norm, env_action, make_env, task_info, task_metrics, task_trace_signals
from slackrl.train.policy import Policy, load_policy, load_policy_bytes

KIND_STREAM = {"deterministic": 0, "perturbed": 1}
CONDITION_STREAM = 2
"""The seed stream of every named test condition: episode i of a seed starts alike in each condition and for each
method, the baseline included (for the variable-impedance task: the same trajectory)."""
Act = Callable[[np.ndarray], np.ndarray]
"""A deterministic policy: flat observation → action in (−1, 1)^|A| (or a discrete action's index, as [index])."""
TestRow = tuple[float, int, float, float, float | None, float]
"""One test episode: return, length, mean action norm, mean ln π(a|s) of the executed actions (NaN for a policy that
cannot score them), for discrete actions the mean entropy of π(·|s) over the visited states (else None), and the mean
ln π of an action sampled from π(·|s) at each visited state (NaN for a policy that cannot sample)."""


def episode_seed(run_seed: int, episode: int, kind: str) -> int:
    """The environment seed of one test episode (independent of the training seeds' streams)."""
    stream = KIND_STREAM.get(kind, CONDITION_STREAM)
    return int(np.random.SeedSequence([int(run_seed), 7_777, stream, int(episode)]).generate_state(1)[0])


class EpisodeResult(NamedTuple):
    """One test episode: its :data:`TestRow` and what the task reports about it."""

    episode_return: float
    length: int
    action_norm: float
    """Mean action norm of the executed actions (‖a‖₂/√|A| in (−1, 1) units for Box actions)."""
    log_pi: float
    """Mean ln π(a|s) of the executed actions under the learned policy (NaN for a policy that cannot score them)."""
    entropy: float | None
    """Discrete actions: the mean entropy of π(·|s) over the visited states (else None)."""
    sampled_log_pi: float
    """Mean ln π(a|s) of an action a ~ π(·|s) sampled at each visited state (not executed): what training's episodic
    ln π measures, at the test's states. NaN for a policy that cannot sample (an imported SB3 actor, a baseline)."""
    metrics: dict[str, float]
    """The task's episode metrics (NaN for one the task did not return)."""
    trace: dict[str, list[float]] | None = None
    """The task's per-step signals, when the episode was traced."""

    @property
    def row(self) -> TestRow:
        """What the store keeps per test episode besides the metrics."""
        return self.episode_return, self.length, self.action_norm, self.log_pi, self.entropy, self.sampled_log_pi


def _observation(obs: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, 1, -1))


class PolicyUnderTest:
    """slackrl's policy as an Act, a = squash(μ(s)), that also scores the action executed at the same state."""

    def __init__(self, policy: Policy) -> None:
        self.actor = policy.actor
        self._mean = self._log_std = None
        self._sampling = torch.Generator()

    def start_episode(self, seed: int) -> None:
        """Seed the draws of :meth:`sampled_log_prob` for the episode whose environment has ``seed``."""
        self._sampling.manual_seed(int(seed))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self._mean, self._log_std = self.actor.distribution(_observation(obs))
        return self.actor.squash(self._mean).reshape(-1).numpy().astype(np.float64)

    def sampled_log_prob(self) -> float:
        """ln π(a|s) at the last state of an action a = squash(μ + σ ε), ε ~ N(0, I), drawn and not executed."""
        noise = torch.randn(self._mean.shape, generator=self._sampling)
        return float(self.actor.sample_from(self._mean, self._log_std, noise)[1])

    def log_prob(self, replaced_by: np.ndarray | None) -> float:
        """ln π(a|s) at the last state: of its own action (u = μ), or of the action that replaced it."""
        u = self._mean if replaced_by is None else self.actor.squash.inverse(
            torch.as_tensor(replaced_by, dtype=torch.float32).view_as(self._mean))
        return float(self.actor.log_prob(self._mean, self._log_std, u))


class DiscretePolicyUnderTest:
    """slackrl's discrete policy as an Act, the index argmax_a π(a|s) as [index], that also scores the action executed
    at the same state and gives π's entropy there."""

    def __init__(self, policy: Policy) -> None:
        self.actor = policy.actor
        self._log_probs: torch.Tensor | None = None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self._log_probs = self.actor.log_probs(_observation(obs)).reshape(-1)
        return np.array([float(self._log_probs.argmax())])

    def log_prob(self, replaced_by: np.ndarray | None) -> float:
        """ln π(a|s) at the last state: of its own action (the argmax), or of the random action that replaced it."""
        index = self._log_probs.argmax() if replaced_by is None else int(np.asarray(replaced_by).reshape(-1)[0])
        return float(self._log_probs[index])

    def entropy(self) -> float:
        """H(π(·|s)) = −Σ_a π(a|s) ln π(a|s) at the last state."""
        return -float(expected_log_pi(self._log_probs))

    def sampled_log_prob(self) -> float:
        """E_{a ~ π(·|s)} ln π(a|s) = −H(π(·|s)) at the last state: the exact mean of a sampled action's ln π."""
        return -self.entropy()


def policy_act(policy: Policy) -> Act:
    """slackrl's policy as an Act: a = squash(μ(s)), or the index argmax_a π(a|s); with ``log_prob`` of the executed
    action (and, discrete, ``entropy`` of π(·|s))."""
    return DiscretePolicyUnderTest(policy) if policy.discrete else PolicyUnderTest(policy)


def neutral_act(act_dim: int) -> Act:
    """A baseline condition's Act: the neutral action, zero in (−1, 1)^|A| (index 0 for ``act_dim`` 1, a discrete
    action's), whatever the observation."""
    return lambda obs: np.zeros(act_dim)


def module_act(actor: Callable) -> Act:
    """A torch module (or callable) from an observation batch (1, obs_dim) to actions in (−1, 1) as an Act."""
    def act(obs: np.ndarray) -> np.ndarray:
        out = actor(torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1)))
        out = out.detach().cpu().numpy() if torch.is_tensor(out) else out
        return np.asarray(out, dtype=np.float64).reshape(-1)
    return act


@torch.no_grad()
def run_episode(act: Act, env: PerturbAction | PerturbDiscreteAction, seed: int, low: np.ndarray,
                high: np.ndarray, metrics: Sequence[str] = (), trace_signals: Sequence[str] = ()) -> EpisodeResult:
    """One test episode: return, length, mean ‖a‖₂/√|A| of the executed actions in (−1, 1) units, mean ln π(a|s)
    of the executed actions — NaN for a policy that cannot score them (an imported SB3 actor, a baseline) —, the
    mean entropy of π(·|s) over the visited states for a policy that gives it, else None, and the mean ln π of an
    action sampled (not executed) at each visited state; the ``metrics`` read from
    ``info['metrics']`` at its last step, ``trace_signals`` from ``info['trace']`` at every step. ``low`` and
    ``high`` are empty for discrete actions."""
    obs, _ = env.reset(seed=seed)
    discrete = isinstance(env.action_space, gym.spaces.Discrete)
    act_dim = int(env.action_space.n) if discrete else len(low)
    log_prob, entropy = getattr(act, "log_prob", None), getattr(act, "entropy", None)
    sampled_log_prob, start_episode = getattr(act, "sampled_log_prob", None), getattr(act, "start_episode", None)
    if start_episode is not None:
        start_episode(seed)
    total, length, norm_sum, log_pi_sum, entropy_sum, done, info = 0.0, 0, 0.0, 0.0, 0.0, False, {}
    sampled_sum = 0.0
    trace: dict[str, list[float]] = {name: [] for name in trace_signals}
    while not done:
        action = act(obs)
        if entropy is not None:
            entropy_sum += entropy()
        sampled_sum += sampled_log_prob() if sampled_log_prob else math.nan
        obs, reward, terminated, truncated, info = env.step(env_action(action, low, high, discrete))
        replaced_by = env.noise if env.perturbed else None
        log_pi_sum += log_prob(replaced_by) if log_prob else math.nan
        total += float(reward)
        length += 1
        norm_sum += action_norm(action if replaced_by is None else replaced_by, act_dim, discrete)
        for name in trace_signals:
            trace[name].append(float(info.get("trace", {}).get(name, math.nan)))
        done = bool(terminated or truncated)
    steps, final = max(length, 1), info.get("metrics", {})
    return EpisodeResult(total, length, norm_sum / steps, log_pi_sum / steps,
                         None if entropy is None else entropy_sum / steps, sampled_sum / steps,
                         {name: float(final.get(name, math.nan)) for name in metrics},
                         trace if trace_signals else None)


def evaluate_act(act: Act, task: str, run_seed: int, episodes: int, kind: str, p: float = 0.0,
                 amplitude: float = 0.0, perturb_squash: str = "tanh", squash_b: float = 1.0,
                 env_kwargs: dict[str, Any] | None = None, traced: int = 0) -> list[EpisodeResult]:
    """``episodes`` seeded test episodes of one policy on ``task`` made with ``env_kwargs`` (a test condition's); a
    Box task's perturbation noise through ``perturb_squash`` ('tanh' | 'squareplus' with ``squash_b``), a discrete
    task's a uniformly random action; the first ``traced`` episodes keep the task's per-step signals."""
    inner = make_env(task, **(env_kwargs or {}))
    if isinstance(inner.action_space, gym.spaces.Discrete):
        env: PerturbAction | PerturbDiscreteAction = PerturbDiscreteAction(inner, p)
        low = high = np.zeros(0)
    else:
        env = PerturbAction(inner, p, amplitude, squash=perturb_squash, squash_b=squash_b)
        low = np.asarray(env.action_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(env.action_space.high, dtype=np.float64).reshape(-1)
    metrics, signals = task_metrics(task), task_trace_signals(task)
    try:
        return [run_episode(act, env, episode_seed(run_seed, i, kind), low, high, metrics,
                            signals if i < traced else ()) for i in range(episodes)]
    finally:
        env.close()


def evaluate_policy(policy: Policy, run_seed: int, episodes: int, kind: str, p: float = 0.0,
                    amplitude: float = 0.0, perturb_squash: str | None = None,
                    env_kwargs: dict[str, Any] | None = None, traced: int = 0) -> list[EpisodeResult]:
    """``episodes`` seeded test episodes of one slackrl policy (perturbation noise of a Box policy: its own squash
    unless ``perturb_squash`` says otherwise), in the task made with ``env_kwargs``."""
    return evaluate_act(policy_act(policy), policy.task, run_seed, episodes, kind, p, amplitude,
                        perturb_squash or policy.config.squash, policy.config.squash_b, env_kwargs, traced)


def load_act(policy_path: str, policy_format: str, task: str) -> Act:
    """The policy a request names: a slackrl policy file, or an SB3 SAC model (.zip) for ``task``."""
    if policy_format == "slackrl":
        return policy_act(load_policy(policy_path))
    if policy_format == "baseline":
        info = task_info(task)
        return neutral_act(1 if info.discrete else info.act_dim)
    if policy_format == "sb3":
        from slackrl.train.sb3_actor import load_sb3_actor

        info = task_info(task)
        if info.discrete:
            raise ConfigError(f"{policy_path}: an SB3 SAC model acts in a Box; {task} has Discrete({info.act_dim}) actions")
        actor, meta = load_sb3_actor(policy_path)
        if (meta.get("obs_dim"), meta.get("act_dim")) not in ((info.obs_dim, info.act_dim), (None, None)):
            raise ConfigError(f"{policy_path}: an SB3 model for {meta.get('obs_dim')} observations and"
                              f" {meta.get('act_dim')} actions; {task} has {info.obs_dim} and {info.act_dim}")
        return module_act(actor)
    raise SlackrlError(f"unknown policy format {policy_format!r}")


@dataclass(frozen=True)
class EvalRequest:
    """One test set to produce for one finished run."""

    run_id: int
    seed: int
    policy_path: str
    kind: str
    p: float
    amplitude: float
    episodes: int
    task: str = ""
    """The task (read from a slackrl policy file itself; needed for an SB3 model and a baseline)."""
    policy_format: str = "slackrl"
    """'slackrl' (a policy file), 'sb3' (an imported SB3 SAC model, .zip) or 'baseline' (no policy: a baseline
    condition's neutral action)."""
    perturb_squash: str = ""
    """The perturbation noise's map for perturbed tests ('tanh' | 'squareplus'); '' for deterministic tests and for
    discrete actions (their perturbation is a uniformly random action)."""
    policy: bytes | None = None
    """The policy file's content, read by the driver (the file is on its disk, not necessarily on a worker's);
    None: the worker reads ``policy_path`` itself."""
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    """A test condition's environment keyword arguments."""
    traced: int = 0
    """How many of the first episodes keep the task's per-step signals."""

    def load(self) -> Policy:
        """The policy to test; SlackrlError naming the file when it is missing, corrupt, unsafe or has non-finite
        weights (a run that diverged: its test would store no number)."""
        if self.policy is None:
            policy = load_policy(self.policy_path)
        else:
            policy = load_policy_bytes(self.policy, f"policy file {self.policy_path}")
        bad = [name for name, value in policy.actor.state_dict().items() if not torch.isfinite(value).all()]
        if bad:
            raise SlackrlError(f"policy file {self.policy_path} has non-finite weights ({bad[0]}): not tested")
        return policy


@dataclass(frozen=True)
class EvalJob:
    """A batch of test requests; an executor job that emits one 'test_set' record per request."""

    requests: tuple[EvalRequest, ...]

    @property
    def run_ids(self) -> list[int]:
        return [r.run_id for r in self.requests]

    def run(self, sink: Sink, device: str = "cpu", stop: threading.Event | None = None) -> None:
        for req in self.requests:
            if stop is not None and stop.is_set():
                return
            env_kwargs = dict(req.env_kwargs)
            try:
                if req.policy_format == "slackrl":
                    policy = req.load()
                    done = evaluate_policy(policy, req.seed, req.episodes, req.kind, req.p, req.amplitude,
                                           req.perturb_squash or None, env_kwargs, req.traced)
                else:
                    act = load_act(req.policy_path, req.policy_format, req.task)
                    done = evaluate_act(act, req.task, req.seed, req.episodes, req.kind, req.p, req.amplitude,
                                        req.perturb_squash or "tanh", env_kwargs=env_kwargs, traced=req.traced)
            except SlackrlError as exc:
                sink.emit(TestFailed(req.run_id, error=str(exc)))
                continue
            except Exception as exc:  # an env error: report it for this run, go on with the rest
                sink.emit(TestFailed(req.run_id, error=f"{type(exc).__name__}: {exc}"))
                continue
            sink.emit(TestSetDone(
                req.run_id, kind=req.kind, p=req.p, amplitude=req.amplitude, perturb_squash=req.perturb_squash,
                rows=[r.row for r in done], metrics=[r.metrics for r in done],
                traces={i: r.trace for i, r in enumerate(done) if r.trace is not None}))


def batch_requests(requests: Sequence[EvalRequest], jobs: int) -> list[EvalJob]:
    """Spread requests round-robin over at most ``jobs`` jobs."""
    jobs = max(1, min(jobs, len(requests)))
    return [EvalJob(tuple(requests[i::jobs])) for i in range(jobs) if requests[i::jobs]]
