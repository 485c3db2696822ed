"""TensorBoard event files, one folder per run, with CleanRL's tags against ``global_step`` (the env step).

Written with the ``tensorboard`` package's own event writer (no TensorFlow): ``pip install 'slackrl[tensorboard]'``.
Both ``slackrl export --format tensorboard`` (from the database) and ``slackrl train --tensorboard DIR`` (live, from
the driver as records arrive) write the same folders and tags, so ``tensorboard --logdir DIR`` and the tools that
read CleanRL's logs open them as they are.
"""

from __future__ import annotations

import datetime as dt
import math
import re
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from slackrl.errors import SlackrlError
from slackrl.records import EpisodeEnded, RunFailed, RunFinished, RunInterrupted, RunRecord, RunStarted

EPISODE_TAGS: dict[str, str] = {
    "episode_return": "charts/episodic_return",
    "length": "charts/episodic_length",
    "log_pi": "charts/log_pi",
    "action_norm": "charts/action_norm",
    "alpha": "losses/alpha",
    "delta": "losses/delta",
    "critic_loss": "losses/qf_loss",
    "actor_loss": "losses/actor_loss",
    "alpha_loss": "losses/alpha_loss",
    "delta_loss": "losses/delta_loss",
}
"""Episode column → tag (CleanRL's SAC names where it has one: episodic_return/length, qf_loss, actor_loss, alpha)."""
TEST_TAGS = {"deterministic": "eval/episodic_return", "perturbed": "eval/perturbed_episodic_return"}
"""Test episodes, against the test episode's index (as CleanRL's evaluation logs them); a task's named test
condition (e.g. 'weight') as ``eval/<condition>_episodic_return``."""


def eval_tag(kind: str) -> str:
    """The tag of a test kind's returns."""
    return TEST_TAGS.get(kind, f"eval/{kind}_episodic_return")
HINT = "TensorBoard event files need the tensorboard package: pip install 'slackrl[tensorboard]'"


def run_folder(run_id: int, task: str, method: str, seed: int, variant: str = "") -> str:
    """CleanRL-style run name, '{task}__{method}__{seed}__{run id}' (the variant joins the method)."""
    name = f"{task}__{method}{'-' + variant if variant else ''}__{seed}__{run_id}"
    return re.sub(r"[^\w.+-]", "_", name)


def episode_scalars(values: Mapping[str, Any]) -> list[tuple[str, float]]:
    """(tag, value) of every finite episode metric (SAC has no Δ: its slack tags are absent, not NaN)."""
    out = []
    for column, tag in EPISODE_TAGS.items():
        value = values.get(column)
        if value is not None and math.isfinite(float(value)):
            out.append((tag, float(value)))
    return out


class RunEvents:
    """One run's event file (created on first use)."""

    def __init__(self, folder: Path) -> None:
        try:
            from tensorboard.compat.proto.event_pb2 import Event, SessionLog
            from tensorboard.compat.proto.summary_pb2 import Summary
            from tensorboard.summary.writer.event_file_writer import EventFileWriter
        except ImportError:
            raise SlackrlError(HINT) from None
        self._event, self._session_log, self._summary = Event, SessionLog, Summary
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self._writer = EventFileWriter(str(folder))

    def scalars(self, step: int, values: Iterable[tuple[str, float]], wall_time: float | None = None) -> None:
        """One event holding every (tag, value) at ``step``."""
        summary = self._summary(value=[self._summary.Value(tag=tag, simple_value=v) for tag, v in values])
        self._writer.add_event(self._event(wall_time=wall_time or time.time(), step=int(step), summary=summary))

    def restart(self, step: int) -> None:
        """A resumed run: TensorBoard drops what this folder holds from ``step`` on (episodes written again)."""
        log = self._session_log(status=self._session_log.START)
        self._writer.add_event(self._event(wall_time=time.time(), step=int(step), session_log=log))

    def close(self) -> None:
        self._writer.close()


def _epoch(stamp: Any) -> float:
    try:
        return dt.datetime.fromisoformat(str(stamp)).timestamp()
    except ValueError:
        return 0.0


EVENT_FILES = "events.out.tfevents.*"


def clear_events(folder: Path) -> int:
    """Remove the event files in one run's folder (nothing else); how many went."""
    removed = 0
    for path in folder.glob(EVENT_FILES) if folder.is_dir() else ():
        if path.is_file():
            path.unlink()
            removed += 1
    return removed


def write_runs(out_dir: Path, runs, episodes, tests) -> list[Path]:
    """Event files of these runs (pandas frames as ``slackrl.results`` returns them); return their folders.
    A run's earlier event files in its folder are replaced, so exporting twice shows every curve once."""
    folders = []
    for run in runs.itertuples():
        folder = out_dir / run_folder(run.run_id, run.task, run.method, run.seed, run.variant)
        clear_events(folder)
        events = RunEvents(folder)
        start = _epoch(run.started_at) if isinstance(run.started_at, str) else 0.0
        try:
            for ep in episodes[episodes["run_id"] == run.run_id].itertuples():
                events.scalars(ep.env_step, episode_scalars(ep._asdict()), start + float(ep.wall_time))
            for t in tests[tests["run_id"] == run.run_id].itertuples():
                events.scalars(t.episode, [(eval_tag(t.kind), float(t.episode_return))], start or None)
        finally:
            events.close()
        folders.append(events.folder)
    return folders


class LiveTensorBoard:
    """``slackrl train --tensorboard DIR``: the driver writes each run's events as its records arrive."""

    def __init__(self, out_dir: str | Path) -> None:
        try:  # fail on a missing package before training, not mid-sweep
            import tensorboard  # noqa: F401
        except ImportError:
            raise SlackrlError(HINT) from None
        self.out_dir = Path(out_dir)
        self.folders: dict[int, str] = {}
        self.open: dict[int, RunEvents] = {}

    def plan(self, rows) -> None:
        """The runs about to train (``RunRow``s): their folder names."""
        for row in rows:
            s = row.spec
            self.folders[row.run_id] = run_folder(row.run_id, s.task, s.method, s.seed, s.variant)

    def _events(self, run_id: int) -> RunEvents:
        if run_id not in self.open:
            self.open[run_id] = RunEvents(self.out_dir / self.folders[run_id])
        return self.open[run_id]

    def update(self, records: list[RunRecord]) -> None:
        for record in records:
            if record.run_id not in self.folders:
                continue
            if isinstance(record, RunStarted) and record.resumed_from_episode:
                self._events(record.run_id).restart(record.env_steps)
            elif isinstance(record, EpisodeEnded):
                self._events(record.run_id).scalars(record.env_step, episode_scalars(vars(record)))
            elif isinstance(record, (RunFinished, RunFailed, RunInterrupted)) and record.run_id in self.open:
                self.open.pop(record.run_id).close()

    def close(self) -> None:
        for events in self.open.values():
            events.close()
        self.open.clear()
