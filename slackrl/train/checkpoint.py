"""Per-member checkpoints: one member's slice of every network, optimiser, target and RNG state.

A member's checkpoint does not depend on the group it trained in, so a resumed run can join any group
of the same task and settings. Every tensor of the learner carries the member axis first; a member's
slice is ``tensor[m]`` and is written back to ``tensor[j]`` of the new group.

A checkpoint holds only tensors and plain values (the numpy bit-generator states are dicts of ints) and is read
with the weights-only loader (:mod:`slackrl.train.tensorfile`): loading one never runs code from it. Checkpoints of
the first format, written by earlier releases, are of the same kind and resume unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from slackrl.algo.learner import Learner
from slackrl.algo.optim.base import BatchedOptimizer
from slackrl.errors import SlackrlError
from slackrl.train.tensorfile import load_tensors, save_tensors

CHECKPOINT_FORMAT = 1


def _slice_module(module: torch.nn.Module, m: int) -> dict[str, torch.Tensor]:
    return {k: v[m].detach().cpu().clone() for k, v in module.state_dict().items()}


@torch.no_grad()
def _load_module(module: torch.nn.Module, j: int, state: dict[str, torch.Tensor]) -> None:
    own = module.state_dict()
    missing = set(own) - set(state)
    if missing:
        raise SlackrlError(f"checkpoint lacks {sorted(missing)[0]} (was it made with other settings?)")
    for k, v in own.items():
        v[j].copy_(state[k].to(v.device))


def _slice_optimizer(opt: BatchedOptimizer, m: int) -> list[dict[str, torch.Tensor]]:
    out = []
    for group in opt.param_groups:
        for p in group["params"]:
            out.append({k: v[m].detach().cpu().clone() for k, v in opt.state.get(p, {}).items() if torch.is_tensor(v)})
    return out


@torch.no_grad()
def _load_optimizer(opt: BatchedOptimizer, j: int, states: list[dict[str, torch.Tensor]], strict: bool = True) -> None:
    """Write saved per-parameter states into slot j; ``strict=False`` restores a prefix of the parameters
    (the temperature optimiser: ln α comes first, and a SAC member has no Δ-network state)."""
    params = [p for group in opt.param_groups for p in group["params"]]
    if strict and len(params) != len(states):
        raise SlackrlError("checkpoint optimiser state does not match the network (other settings?)")
    for p, saved in zip(params, states):
        if not saved:
            continue
        if not opt.state[p]:
            opt.init_state(p)  # type: ignore[attr-defined]
        state = opt.state[p]  # after init_state: AdaTerm's makes new dicts (views into its flat state)
        for k, v in saved.items():
            state[k][j].copy_(v.to(p.device))


def _slice_nested(obj: Any, m: int) -> Any:
    if torch.is_tensor(obj):
        return obj[m].detach().cpu().clone()
    if isinstance(obj, dict):
        return {k: _slice_nested(v, m) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_slice_nested(v, m) for v in obj]
    return obj


@torch.no_grad()
def _load_nested(current: Any, j: int, saved: Any) -> Any:
    if torch.is_tensor(current):
        current[j].copy_(saved.to(current.device))
        return current
    if isinstance(current, dict):
        return {k: _load_nested(v, j, saved[k]) for k, v in current.items()}
    if isinstance(current, (list, tuple)):
        return [_load_nested(v, j, s) for v, s in zip(current, saved)]
    return saved


def learner_member_state(learner: Learner, m: int) -> dict[str, Any]:
    """Everything of member m inside the learner: weights, optimiser and target-update state, RNG streams."""
    return {
        "actor": _slice_module(learner.actor, m),
        "critic": _slice_module(learner.critic, m),
        "critic_target": _slice_module(learner.critic_target, m),
        "temperature": _slice_module(learner.temperature, m),
        "actor_opt": _slice_optimizer(learner.actor_opt, m),
        "critic_opt": _slice_optimizer(learner.critic_opt, m),
        "temperature_opt": _slice_optimizer(learner.temperature_opt, m),
        "target_update": _slice_nested(learner.target_update.state_dict(), m),
        "rollout_gen": learner.rollout_gens[m].get_state(),
        "update_gen": learner.update_gens[m].get_state(),
        "replay_rng": learner.replay_rngs[m].bit_generator.state,
        "uniform_rng": learner.uniform_rngs[m].bit_generator.state,
    }


def load_learner_member_state(learner: Learner, j: int, state: dict[str, Any]) -> None:
    """Write a saved member's state into slot j of ``learner``."""
    _load_module(learner.actor, j, state["actor"])
    _load_module(learner.critic, j, state["critic"])
    _load_module(learner.critic_target, j, state["critic_target"])
    temp_state = dict(state["temperature"])
    own_temp = learner.temperature.state_dict()
    if set(own_temp) - set(temp_state):
        # a SAC member resumed into a group that also holds slack members: its Δ network stays fresh and unused
        temp_state = {**{k: v[j].detach().cpu() for k, v in own_temp.items()}, **temp_state}
    _load_module(learner.temperature, j, {k: v for k, v in temp_state.items() if k in own_temp})
    _load_optimizer(learner.actor_opt, j, state["actor_opt"])
    _load_optimizer(learner.critic_opt, j, state["critic_opt"])
    _load_optimizer(learner.temperature_opt, j, state["temperature_opt"], strict=False)
    learner.target_update.load_state_dict(_load_nested(learner.target_update.state_dict(), j, state["target_update"]))
    learner.rollout_gens[j].set_state(state["rollout_gen"])
    learner.update_gens[j].set_state(state["update_gen"])
    learner.replay_rngs[j].bit_generator.state = state["replay_rng"]
    learner.uniform_rngs[j].bit_generator.state = state["uniform_rng"]


@dataclass(frozen=True)
class MemberCheckpoint:
    """One member's saved training state: what resuming it needs."""

    run_id: int
    sweep: str
    """The dispatch that wrote it (see :attr:`slackrl.train.trainer.GroupSpec.sweep`)."""
    learner: dict[str, Any]
    """:func:`learner_member_state`."""
    buffer: dict[str, Any]
    """The member's replay buffer slice (:meth:`slackrl.algo.buffer.ReplayBuffer.member_state`)."""
    env_steps: int
    episodes: int
    wall_time: float
    env_rng: dict[str, Any]
    """The environment's numpy bit-generator state."""

    def to_blob(self) -> dict[str, Any]:
        """The file's content (the layout of :data:`CHECKPOINT_FORMAT`)."""
        return {"format": CHECKPOINT_FORMAT, "run_id": self.run_id, "sweep": self.sweep, "learner": self.learner,
                "buffer": self.buffer, "env_rng": self.env_rng,
                "progress": {"env_steps": self.env_steps, "episodes": self.episodes, "wall_time": self.wall_time}}

    @classmethod
    def from_blob(cls, blob: Any, path: str | Path) -> MemberCheckpoint:
        """The checkpoint a file's content holds; SlackrlError naming the file when its layout is not one."""
        try:
            if blob.get("format") != CHECKPOINT_FORMAT:
                raise SlackrlError(f"checkpoint {path} has an unknown format")
            progress = blob["progress"]
            return cls(run_id=int(blob["run_id"]), sweep=str(blob.get("sweep", "")), learner=blob["learner"],
                       buffer=blob["buffer"], env_steps=int(progress["env_steps"]), episodes=int(progress["episodes"]),
                       wall_time=float(progress["wall_time"]), env_rng=blob["env_rng"])
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise SlackrlError(f"checkpoint {path} has an unknown format (missing or bad {exc})") from None


def save_checkpoint(path: Path, checkpoint: MemberCheckpoint) -> None:
    """Write a member checkpoint atomically (temporary file, fsync, rename)."""
    save_tensors(checkpoint.to_blob(), path)


def load_checkpoint(path: str | Path) -> MemberCheckpoint:
    """Read a member checkpoint; SlackrlError naming the file when it is missing, corrupt, or asks for unpickling."""
    return MemberCheckpoint.from_blob(load_tensors(Path(path), "checkpoint"), path)
