"""What a trained member's policy file holds, and loading one (what evaluation needs to rebuild it).

The trainer sends the file's content to the driver inside the run's ``finished`` record; the driver writes it.

A policy file holds only tensors and plain values and is read with the weights-only loader
(:mod:`slackrl.train.tensorfile`): loading one never runs code from it. Files of the first format, written by
earlier releases, are of the same kind and load unchanged. A discrete task's file says so (``action_space``);
one without that key holds a squashed-Gaussian actor.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from slackrl.algo.discrete import CategoricalActor, expected_log_pi
from slackrl.algo.nets import Actor
from slackrl.algo.squash import make_squash
from slackrl.config import TrainConfig
from slackrl.errors import SlackrlError
from slackrl.train.envs import env_action
from slackrl.train.tensorfile import load_tensor_bytes, load_tensors

POLICY_FORMAT = 1


def policy_blob(actor_state: dict, config: TrainConfig, task: str, obs_dim: int, act_dim: int,
                action_low: np.ndarray, action_high: np.ndarray, discrete: bool = False) -> dict:
    """One member's actor (M = 1) with everything needed to rebuild and rescale it: what a policy file holds.

    The trainer sends it to the driver as bytes (:func:`~slackrl.train.tensorfile.tensor_bytes`) inside the run's
    ``finished`` record; the driver writes the file."""
    return {
        "format": POLICY_FORMAT,
        "task": task,
        "action_space": "discrete" if discrete else "box",
        "config": dataclasses.asdict(config),
        "obs_dim": int(obs_dim),
        "act_dim": int(act_dim),
        "action_low": np.asarray(action_low).tolist(),
        "action_high": np.asarray(action_high).tolist(),
        "actor": actor_state,
    }


@dataclasses.dataclass
class Policy:
    """A loaded policy: the actor (M = 1) and the task's action bounds (empty for discrete actions)."""

    actor: Actor | CategoricalActor
    task: str
    action_low: np.ndarray
    action_high: np.ndarray
    config: TrainConfig
    act_dim: int
    """|A|: action dimensions, or the number of discrete actions."""
    discrete: bool = False

    @torch.no_grad()
    def deterministic_action(self, obs: np.ndarray) -> np.ndarray:
        """The test action for one observation: squash(μ(s)) in (−1, 1)^|A|, or the index argmax_a π(a|s) as
        a one-element array."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, 1, -1))
        return self.actor.deterministic(obs_t).reshape(-1).numpy().astype(np.float64)

    @torch.no_grad()
    def entropy(self, obs: np.ndarray) -> float:
        """H(π(·|s)) of a discrete policy at one observation."""
        log_probs = self.actor.log_probs(torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, 1, -1)))
        return -float(expected_log_pi(log_probs))

    def env_action(self, action: np.ndarray):
        """What env.step takes for ``action`` (the rescaled Box action, or the discrete index)."""
        return env_action(action, self.action_low, self.action_high, self.discrete)


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> Policy:
    """Rebuild a saved policy; SlackrlError for a missing, unreadable or unsafe file (one that asks for unpickling)."""
    return _rebuild(load_tensors(Path(path), "policy file", map_location=device), f"policy file {path}", device)


def load_policy_bytes(data: bytes, label: str, device: str | torch.device = "cpu") -> Policy:
    """:func:`load_policy` for a policy file's content in memory; ``label`` names it in errors."""
    return _rebuild(load_tensor_bytes(data, label, map_location=device), label, device)


def _rebuild(blob: object, label: str, device: str | torch.device) -> Policy:
    found = blob.get("format") if isinstance(blob, dict) else None
    if found != POLICY_FORMAT:
        raise SlackrlError(f"{label} has format {found!r}; this slackrl reads format {POLICY_FORMAT}"
                           " (written by another version of slackrl, or not a slackrl policy)")
    try:
        fields = dict(blob["config"])
        fields["hidden"] = tuple(fields["hidden"])
        config = TrainConfig(**fields)
        discrete = blob.get("action_space", "box") == "discrete"
        if discrete:
            actor = CategoricalActor(1, blob["obs_dim"], blob["act_dim"], config.hidden, config.norm)
        else:
            actor = Actor(1, blob["obs_dim"], blob["act_dim"], config.hidden, config.norm,
                          make_squash(config.squash, config.squash_b), config.log_std_min, config.log_std_max)
        actor.load_state_dict(blob["actor"])
        policy = Policy(actor, str(blob["task"]), np.asarray(blob["action_low"], dtype=np.float64),
                        np.asarray(blob["action_high"], dtype=np.float64), config, int(blob["act_dim"]), discrete)
    except Exception as exc:  # wrong format, mismatched shapes
        raise SlackrlError(f"{label} is corrupt or unreadable: {type(exc).__name__}: {exc}") from None
    actor.to(device).eval()
    return policy
