"""One check for every learner: a group resumed from its members' checkpoints records what the uninterrupted one did."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slackrl.config import TrainConfig
from slackrl.experiments import Budget
from slackrl.records import CheckpointSaved, EpisodeEnded, ListSink, RunFinished
from slackrl.train.trainer import GroupSpec, MemberSpec, train_group


def episode_rows(sink: ListSink) -> dict[int, list[dict]]:
    """Each run's episode records without their wall time, in order."""
    out: dict[int, list[dict]] = {}
    for r in sink.of_type(EpisodeEnded):
        out.setdefault(r.run_id, []).append({k: v for k, v in vars(r).items() if k != "wall_time"})
    return out


def check_resume_equals_uninterrupted(task: str, config: TrainConfig, members: tuple[MemberSpec, ...], episodes: int,
                                      resume_at: int, folder: Path) -> ListSink:
    """Train ``members`` for ``episodes`` episodes (``config`` must checkpoint every episode), then again from each
    member's checkpoint after ``resume_at`` episodes in a fresh storage folder; assert the resumed episodes equal
    the uninterrupted ones. Returns the uninterrupted group's records."""
    whole = ListSink()
    train_group(GroupSpec(task, config, Budget("episodes", episodes), members, str(folder)), whole)
    saved = {r.run_id: r.path for r in whole.of_type(CheckpointSaved) if r.episode == resume_at}
    assert set(saved) == {m.run_id for m in members}
    resumed = ListSink()
    (folder / "again").mkdir()  # --storage must exist
    again = tuple(MemberSpec(m.run_id, m.method, m.seed, saved[m.run_id]) for m in members)
    train_group(GroupSpec(task, config, Budget("episodes", episodes), again, str(folder / "again")), resumed)
    assert len(resumed.of_type(RunFinished)) == len(members)
    for m in members:
        assert len(episode_rows(resumed)[m.run_id]) == episodes - resume_at
        np.testing.assert_equal(episode_rows(resumed)[m.run_id], episode_rows(whole)[m.run_id][resume_at:])
    return whole
