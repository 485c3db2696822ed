"""Trains a group of members on one task in lockstep and emits one record per finished episode.

No SQL here: records go to a :class:`~slackrl.records.Sink`. Each member has its own environment,
replay buffer slice, random streams and budget; a member that reaches its budget or fails stops while
the others go on.
"""

from __future__ import annotations

import socket
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from slackrl.algo.buffer import ReplayBuffer
from slackrl.algo.discrete import DiscreteLearner
from slackrl.algo.learner import Learner
from slackrl.config import Budget, TrainConfig
from slackrl.errors import SlackrlError
from slackrl.files import artifacts
from slackrl.files.shared_folder import check_worker_storage
from slackrl.records import (
    CheckpointSaved,
    EpisodeEnded,
    RunFailed,
    RunFinished,
    RunInterrupted,
    RunRecord,
    RunStarted,
    Sink,
)
from slackrl.train.checkpoint import (
    MemberCheckpoint,
    learner_member_state,
    load_checkpoint,
    load_learner_member_state,
    save_checkpoint,
)
from slackrl.train.envs import action_norm, env_action, make_env, task_info
from slackrl.train.policy import policy_blob
from slackrl.train.runtime import keep_freed_memory, subnormals_flushed, use_compile_cache
from slackrl.train.tensorfile import tensor_bytes

STAT_NAMES = ("critic_loss", "actor_loss", "alpha_loss", "delta_loss", "delta")
"""The update statistics averaged over each episode into its record."""
CHECKED = ("critic_loss", "actor_loss", "alpha_loss", "delta_loss")
"""The losses that fail a member when they stop being finite (a SAC member's Δ loss is NaN by definition)."""
assert STAT_NAMES[: len(CHECKED)] == CHECKED  # so the checked losses are the first columns of the statistics


@dataclass(frozen=True)
class MemberSpec:
    """One run inside a group; ``checkpoint`` resumes it from a saved member checkpoint."""

    run_id: int
    method: str
    seed: int
    checkpoint: str | None = None


@dataclass(frozen=True)
class GroupSpec:
    """Runs of one task and one TrainConfig, trained together."""

    task: str
    config: TrainConfig
    budget: Budget
    members: tuple[MemberSpec, ...]
    storage: str = "results"
    """The folder whose checkpoints/ the members' checkpoints go to (``--storage``: on a cluster, one every node
    mounts). Policies are not written here: they travel to the driver inside the ``finished`` record."""
    file_prefix: str = ""
    """Start of every checkpoint file name (the CLI uses the database's name, so that two databases in one folder
    never share a run-1.pt)."""
    sweep: str = ""
    """The driver's name for this dispatch ('' outside a sweep). Checkpoints carry it, so that this group, restarted
    after a lost node, resumes each member from the newest checkpoint this same dispatch wrote (its records are
    all with the driver), and never from one of another sweep, whose records may have been lost with its driver."""
    final_checkpoint: bool = False
    """Also checkpoint each member as it finishes (``--keep-checkpoints``), so that a finished run's kept checkpoint
    is its final state — critics, optimisers and replay buffer included — not the last periodic one."""

    @property
    def run_ids(self) -> list[int]:
        return [m.run_id for m in self.members]

    def run(self, sink: Sink, device: str = "cpu", stop: threading.Event | None = None) -> None:
        """The executor entry point: train this group."""
        train_group(self, sink, device, stop)


@dataclass
class MemberCounters:
    """Per-member counters, carried across checkpoints."""

    env_steps: int = 0
    episodes: int = 0
    wall_offset: float = 0.0
    ep_return: float = 0.0
    ep_length: int = 0
    ep_log_pi: list[float] = field(default_factory=list)
    ep_norm_sum: float = 0.0


def buffer_capacity(config: TrainConfig, budget: Budget, max_episode_steps: int | None) -> int:
    """Never allocate more transitions than the budget can produce."""
    if budget.unit == "steps":
        return min(config.buffer_size, budget.amount)
    if max_episode_steps:
        return min(config.buffer_size, budget.amount * max_episode_steps)
    return config.buffer_size


class GroupTrainer:
    """Lockstep rollout + batched updates for the members of one :class:`GroupSpec`."""

    def __init__(self, spec: GroupSpec, sink: Sink, device: str | torch.device = "cpu",
                 stop: threading.Event | None = None) -> None:
        keep_freed_memory()
        self.spec, self.sink, self.stop = spec, sink, stop
        self.cfg = spec.config
        self.info = task_info(spec.task)
        members = spec.members
        self.M = len(members)
        learner = DiscreteLearner if self.info.discrete else Learner  # picked by the task's action space
        self.learner = learner(self.cfg, self.info.obs_dim, self.info.act_dim, [m.seed for m in members],
                               [m.method for m in members], device, episode_steps=self.info.max_episode_steps)
        if self.learner.compile == "on":
            use_compile_cache(spec.storage)
        capacity = buffer_capacity(self.cfg, spec.budget, self.info.max_episode_steps)
        self.buffer = ReplayBuffer(self.M, capacity, self.info.obs_dim, self.learner.action_width, self.learner.device,
                                   n_step=self.cfg.n_step, gamma=self.cfg.gamma,
                                   states_between=self.cfg.n_step_entropy)
        self.counters = [MemberCounters() for _ in members]
        self.active = np.ones(self.M, dtype=bool)
        self.envs = [make_env(spec.task) for _ in members]
        self.obs = np.zeros((self.M, self.info.obs_dim), dtype=np.float32)
        dev = self.learner.device
        self.stat_sums = torch.zeros(self.M, len(STAT_NAMES), device=dev)
        self.stat_counts = np.zeros(self.M, dtype=np.int64)
        self.nonfinite = torch.zeros(self.M, len(CHECKED), dtype=torch.bool, device=dev)
        self.started = time.time()
        if self.cfg.checkpoint_every or any(m.checkpoint for m in members):
            try:
                check_worker_storage(spec.storage, spec.sweep)
            except SlackrlError as exc:  # this node cannot reach the storage: every member fails at once
                for j in range(self.M):
                    self._fail(j, str(exc))
                return
        for j, member in enumerate(members):
            try:
                self._start_member(j, member)
            except SlackrlError as exc:  # a corrupt checkpoint fails that member only
                self._fail(j, str(exc))
        if self.active.any():  # compiling now, while the display says so (the 'started' records name compile)
            shaped = self.buffer.sample(self.cfg.batch_size, self.learner.replay_rngs, np.zeros(self.M, dtype=bool))
            # zeros of the batch's shapes: the rows it read may never have been written (the buffer is allocated
            # uninitialised), and a discrete learner's stored actions index its Q-values
            self.learner.compile_now(shaped.zeros_like())

    # ----------------------------------------------------------------- setup
    def _start_member(self, j: int, member: MemberSpec) -> None:
        env = self.envs[j]
        obs, _ = env.reset(seed=member.seed)
        resumed_from = None
        checkpoint, saved = self._resume_point(member)
        if checkpoint and saved is None and not Path(checkpoint).is_file():
            self._end(j, RunFailed(member.run_id, checkpoint_unreachable=True, error=(
                f"checkpoint {checkpoint} is missing on node {socket.gethostname()} (on a cluster, --storage must be a"
                " folder every node mounts); --retry-failed trains the run again from scratch")))
            return
        if checkpoint:
            saved = saved if saved is not None else load_checkpoint(checkpoint)
            load_learner_member_state(self.learner, j, saved.learner)
            self.buffer.load_member_state(j, saved.buffer)
            self.counters[j] = MemberCounters(env_steps=saved.env_steps, episodes=saved.episodes, wall_offset=saved.wall_time)
            env.unwrapped.np_random.bit_generator.state = saved.env_rng
            obs, _ = env.reset()
            resumed_from = saved.episodes
        self.obs[j] = np.asarray(obs, dtype=np.float32).reshape(-1)
        self.sink.emit(RunStarted(member.run_id, resumed_from_episode=resumed_from, checkpoint=checkpoint,
                                  env_steps=self.counters[j].env_steps, precision=self.learner.precision,
                                  compile=self.learner.compile, node=socket.gethostname()))
        if self._done(j):
            self._finish(j)

    def _resume_point(self, member: MemberSpec) -> tuple[str | None, MemberCheckpoint | None]:
        """The checkpoint to resume from, and its content when already read: the newest one this sweep wrote for the
        member (a group restarted after a lost node), else the one the driver named."""
        if not self.spec.sweep:
            return member.checkpoint, None
        named = artifacts.checkpoint_episode(member.checkpoint, self.spec.file_prefix, member.run_id) \
            if member.checkpoint else None
        found = artifacts.run_checkpoints(self.spec.storage, self.spec.file_prefix, member.run_id)
        episodes = {path: artifacts.checkpoint_episode(path, self.spec.file_prefix, member.run_id) for path in found}
        newer = sorted((ep, path) for path, ep in episodes.items() if ep is not None and (named is None or ep > named))
        for _, path in reversed(newer):
            try:
                saved = load_checkpoint(path)
            except SlackrlError:  # unreadable: not one to resume from
                continue
            if saved.sweep == self.spec.sweep:
                return str(path), saved
        return member.checkpoint, None

    def _checkpoint_path(self, run_id: int, episodes: int) -> Path:
        # one file per checkpointed episode, so the database's checkpoint_path never names a file that a later
        # save overwrote: that save's record (and those of the episodes before it) may never reach the database
        # when the driver dies with records in flight, and resuming from it would leave a gap in the curve.
        # The writer deletes superseded files once the database no longer names them.
        return artifacts.checkpoint_path(self.spec.storage, self.spec.file_prefix, run_id, episodes)

    # ----------------------------------------------------------------- loop
    def run(self) -> None:
        """Train until every member has reached its budget, failed, or ``stop`` is set."""
        try:
            while self.active.any():
                if self.stop is not None and self.stop.is_set():
                    for j in np.flatnonzero(self.active):
                        self._end(j, RunInterrupted(self.spec.members[j].run_id))
                    self.active[:] = False
                    break
                self._step()
        finally:
            for env in self.envs:
                env.close()

    def _step(self) -> None:
        learning_starts = self.cfg.learning_starts
        steps = np.array([p.env_steps for p in self.counters])
        explore = self.active & (steps >= learning_starts)
        warmup = self.active & ~explore
        actions, log_pi = np.zeros((self.M, self.learner.action_width), np.float32), np.full(self.M, np.nan)
        if explore.any():
            actions, log_pi = self.learner.act(self.obs, explore)
        if warmup.any():
            actions[warmup] = self.learner.uniform_actions(np.flatnonzero(warmup))[warmup]
        stepped, next_obs, rewards, terms, ended = [], [], [], [], []
        info = self.info
        for j in np.flatnonzero(self.active):
            try:
                o2, r, terminated, truncated, _ = self.envs[j].step(
                    env_action(actions[j], info.action_low, info.action_high, info.discrete))
            except Exception as exc:  # an env error fails this member only
                self._fail(j, f"environment error at env step {self.counters[j].env_steps}: {type(exc).__name__}: {exc}")
                continue
            o2 = np.asarray(o2, dtype=np.float32).reshape(-1)
            stepped.append(j), next_obs.append(o2), rewards.append(float(r)), terms.append(float(terminated))
            p = self.counters[j]
            p.env_steps += 1
            p.ep_return += float(r)
            p.ep_length += 1
            p.ep_norm_sum += action_norm(actions[j], info.act_dim, info.discrete)
            if explore[j]:
                p.ep_log_pi.append(float(log_pi[j]))
            ended.append(bool(terminated or truncated))
        if not stepped:
            return
        idx = np.asarray(stepped)
        next_arr = np.stack(next_obs)
        self.buffer.add(idx, self.obs[idx], actions[idx], self.cfg.reward_scale * np.asarray(rewards), next_arr,
                        np.asarray(terms), np.asarray(ended))
        self.obs[idx] = next_arr
        ready = np.zeros(self.M, dtype=bool)
        ready[idx] = np.array([self.counters[j].env_steps > learning_starts for j in idx])
        for _ in range(self.cfg.gradient_steps if ready.any() else 0):
            self._update(ready)
        for j, is_end in zip(idx, ended):
            if is_end:
                self._end_episode(j)
            elif self.spec.budget.unit == "steps" and self._done(j):
                self._finish(j)

    def _update(self, ready: np.ndarray) -> None:
        batch = self.buffer.sample(self.cfg.batch_size, self.learner.replay_rngs, ready)
        out = self.learner.update(batch, ready)
        stats = torch.stack([getattr(out, k) for k in STAT_NAMES], dim=1)
        bad = ~torch.isfinite(stats[:, : len(CHECKED)])
        bad[:, CHECKED.index("delta_loss")] &= self.learner.temperature.slack_mask()
        if not ready.all():  # members that did not update add nothing
            mask = torch.as_tensor(ready, device=stats.device)[:, None]
            stats, bad = torch.where(mask, stats, torch.zeros((), device=stats.device)), bad & mask
        self.stat_sums += stats
        self.stat_counts[ready] += 1
        self.nonfinite |= bad

    # ----------------------------------------------------------------- episode and member ends
    def _degrees_of_freedom(self, j: int) -> dict[str, float]:
        """Member j's median ν of the optimiser and of the target rule, for those of the two the run uses."""
        optimiser, target = self.learner.degrees_of_freedom()
        named = (("nu_optimizer", optimiser), ("nu_target", target))
        return {name: float(values[j]) for name, values in named if values is not None}

    def _end_episode(self, j: int) -> None:
        if self._check_finite(j):
            return
        p, run_id = self.counters[j], self.spec.members[j].run_id
        n = int(self.stat_counts[j])
        means = (self.stat_sums[j] / n).tolist() if n else [float("nan")] * len(STAT_NAMES)
        self.sink.emit(EpisodeEnded(
            run_id,
            episode=p.episodes,
            env_step=p.env_steps,
            episode_return=p.ep_return,
            length=p.ep_length,
            log_pi=float(np.mean(p.ep_log_pi)) if p.ep_log_pi else float("nan"),
            action_norm=p.ep_norm_sum / max(p.ep_length, 1),
            alpha=float(self.learner.alpha()[j]),
            **self._degrees_of_freedom(j),
            wall_time=self._wall(j),
            **dict(zip(STAT_NAMES, means)),
        ))
        p.episodes += 1
        p.ep_return, p.ep_length, p.ep_log_pi, p.ep_norm_sum = 0.0, 0, [], 0.0
        self.stat_sums[j] = 0.0
        self.stat_counts[j] = 0
        if self._done(j):
            self._finish(j)
            return
        every = self.cfg.checkpoint_every
        if every and p.episodes % every == 0:
            self._checkpoint(j)
        obs, _ = self.envs[j].reset()
        self.learner.start_episode(j)
        self.obs[j] = np.asarray(obs, dtype=np.float32).reshape(-1)

    def _check_finite(self, j: int) -> bool:
        """Fail member j if any of its losses went NaN/inf since the last check; True when it failed."""
        bad = self.nonfinite[j].cpu().numpy()
        if not bad.any():
            return False
        quantity = CHECKED[int(np.flatnonzero(bad)[0])]
        self._fail(j, f"non-finite {quantity} by env step {self.counters[j].env_steps} (episode {self.counters[j].episodes})")
        return True

    def _done(self, j: int) -> bool:
        p, budget = self.counters[j], self.spec.budget
        return (p.env_steps if budget.unit == "steps" else p.episodes) >= budget.amount

    def _wall(self, j: int) -> float:
        return self.counters[j].wall_offset + (time.time() - self.started)

    def _checkpoint(self, j: int) -> None:
        member = self.spec.members[j]
        p = self.counters[j]
        path = self._checkpoint_path(member.run_id, p.episodes)
        save_checkpoint(path, MemberCheckpoint(
            run_id=member.run_id,
            sweep=self.spec.sweep,
            learner=learner_member_state(self.learner, j),
            buffer=self.buffer.member_state(j),
            env_steps=p.env_steps,
            episodes=p.episodes,
            wall_time=self._wall(j),
            env_rng=self.envs[j].unwrapped.np_random.bit_generator.state,
        ))
        self.sink.emit(CheckpointSaved(member.run_id, path=str(path), episode=p.episodes))

    def _finish(self, j: int) -> None:
        if self._check_finite(j):
            return
        if self.spec.final_checkpoint:
            self._checkpoint(j)
        policy = tensor_bytes(policy_blob(self.learner.member_actor_state(j), self.cfg, self.spec.task,
                                          self.info.obs_dim, self.info.act_dim, self.info.action_low,
                                          self.info.action_high, self.info.discrete))
        self._end(j, RunFinished(self.spec.members[j].run_id, policy=policy, episodes=self.counters[j].episodes,
                                 env_steps=self.counters[j].env_steps))

    def _fail(self, j: int, message: str) -> None:
        self._end(j, RunFailed(self.spec.members[j].run_id, error=message))

    def _end(self, j: int, record: RunRecord) -> None:
        """Member j stops with ``record``."""
        self.active[j] = False
        self.sink.emit(record)


def train_group(spec: GroupSpec, sink: Sink, device: str = "cpu", stop: threading.Event | None = None) -> None:
    """Train one group; a crash outside any single member marks every unfinished member failed."""
    trainer = None
    try:
        with subnormals_flushed():  # from before the first torch op (see slackrl.train.runtime); a no-op in pool workers
            trainer = GroupTrainer(spec, sink, device, stop)
            trainer.run()
    except Exception as exc:
        message = f"{type(exc).__name__}: {exc}"
        detail = traceback.format_exc(limit=3)
        for j, member in enumerate(spec.members):
            if trainer is None or trainer.active[j]:
                sink.emit(RunFailed(member.run_id, error=message, traceback=detail))
