"""The live view of a sweep: a rich progress bar over every claimed run's budget (on a terminal), plain progress
lines at a steady interval and per finished run (in a log, CI or a batch job), and the final summary."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Callable

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from slackrl.cli.terminal import labelled
from slackrl.records import EpisodeEnded, RunFinished, RunRecord, RunStarted

if TYPE_CHECKING:  # the scheduler pulls torch in: `slackrl eval` imports this module for its exit status only
    from slackrl.store.writer import RunRow
    from slackrl.sweep.scheduler import SweepSummary


LINE_INTERVAL_S = 30.0
"""Seconds between two plain progress lines when the output is not a terminal."""


def _fmt_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


class SweepProgress:
    """Advances by env steps (or episodes, for episode budgets) as records arrive.

    On a terminal: a rich progress bar. Otherwise (``make demo > log``, CI, Slurm) one plain line every
    ``interval`` seconds and one per finished run; a background thread keeps the interval while no record arrives
    (``ticker=False``: lines only as records arrive). ``enabled=False`` (``--quiet``) shows neither."""

    def __init__(self, console: Console, enabled: bool = True, interval: float = LINE_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic, ticker: bool = True) -> None:
        self.console, self.enabled = console, enabled
        self.lines = enabled and not console.is_terminal
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[unit]}"),
            TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[latest]}", markup=False),
            console=console, disable=not enabled or self.lines, transient=False,
        )
        self.interval, self.clock = interval, clock
        self.started = self.last_line = clock()
        self.bar = None
        self.runs: dict[int, RunRow] = {}
        self.done: dict[int, int] = {}
        self.finished = 0
        self.episodes = 0
        self.latest = ""
        self.total, self.unit = 0, "units"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick_loop, name="progress-lines", daemon=True) \
            if self.lines and ticker else None

    def __enter__(self) -> "SweepProgress":
        self.progress.__enter__()
        if self._ticker is not None:
            self._ticker.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._ticker is not None and self._ticker.is_alive():
            self._stop.set()
            self._ticker.join()
        self.progress.__exit__(*exc)

    def _tick_loop(self) -> None:
        while not self._stop.wait(min(1.0, self.interval)):
            self.tick()

    def tick(self) -> None:
        """A line when ``interval`` seconds passed since the last one, whether records arrived or not."""
        with self._lock:
            if self.bar is not None and self.runs and self.clock() - self.last_line >= self.interval:
                self._line()

    def plan(self, rows: list[RunRow]) -> None:
        """Size the bar for the runs about to train."""
        with self._lock:
            self._plan(rows)

    def _plan(self, rows: list[RunRow]) -> None:
        self.runs = {r.run_id: r for r in rows}
        units = {r.spec.budget.unit for r in rows}
        unit = units.pop() if len(units) == 1 else "units"
        total = sum(r.spec.budget.amount for r in rows)
        self.total, self.unit = total, unit
        self.bar = self.progress.add_task(f"training {len(rows)} runs", total=max(total, 1), unit=unit, latest="")
        self.started = self.last_line = self.clock()
        if self.lines and rows:
            self._line()

    def update(self, records: list[RunRecord]) -> None:
        with self._lock:
            self._update(records)

    def _update(self, records: list[RunRecord]) -> None:
        if self.bar is None:
            return
        for record in records:
            row = self.runs.get(record.run_id)
            if row is None:
                continue
            if isinstance(record, RunStarted):
                start = record.resumed_from_episode or 0
                self.done[record.run_id] = record.env_steps if row.spec.budget.unit == "steps" else start
                if record.compile == "on":  # its group compiles before its first step
                    self.progress.update(self.bar, latest=f"compiling · {row.spec.task} {row.spec.method}/s{row.spec.seed}")
            elif isinstance(record, EpisodeEnded):
                self.episodes += 1
                now = record.env_step if row.spec.budget.unit == "steps" else record.episode + 1
                delta = now - self.done.get(record.run_id, 0)
                self.done[record.run_id] = now
                self.latest = f"ep {self.episodes} · {row.spec.task} {row.spec.method}/s{row.spec.seed} R={record.episode_return:.1f}"
                self.progress.update(self.bar, advance=max(delta, 0), latest=self.latest)
            elif isinstance(record, RunFinished):  # a steps budget ends mid-episode: count the unrecorded tail
                delta = row.spec.budget.amount - self.done.get(record.run_id, 0)
                self.done[record.run_id] = row.spec.budget.amount
                self.finished += 1
                self.progress.update(self.bar, advance=max(delta, 0))
                if self.lines:
                    self._line(f"run {record.run_id} finished ({row.spec.task} {row.spec.method} seed {row.spec.seed})")
        if self.lines and self.clock() - self.last_line >= self.interval:
            self._line()

    def _line(self, event: str = "") -> None:
        """One plain progress line: done/total, runs finished, elapsed, a naive ETA, the latest episode."""
        done = sum(self.done.values())
        elapsed = self.clock() - self.started
        eta = _fmt_duration(elapsed * (self.total - done) / done) if 0 < done < self.total else "?" if not done else "0m00s"
        pct = f" ({100 * done / self.total:.0f}%)" if self.total else ""
        parts = [f"training {len(self.runs)} runs: {done}/{self.total} {self.unit}{pct}",
                 f"{self.finished} finished", f"elapsed {_fmt_duration(elapsed)}", f"ETA {eta}"]
        parts += [p for p in (event, self.latest) if p]
        self.console.print(" · ".join(parts), highlight=False, markup=False, soft_wrap=True)
        self.last_line = self.clock()

    def print_summary(self, summary: SweepSummary) -> int:
        """Print what happened; return the exit status (130 when interrupted, 1 when a run failed, else 0)."""
        c = self.console
        c.print(
            labelled(f"{summary.experiment}:", "bold", f"{summary.total} runs · trained {len(summary.trained)} · finished"
            f" {len(summary.finished)} · failed {len(summary.failed)} · skipped {summary.skipped_finished} finished"
            + (f", {summary.skipped_failed} failed (use --retry-failed)" if summary.skipped_failed else "")
            + (f", {summary.busy_elsewhere} being trained by another process" if summary.busy_elsewhere else "")),
            highlight=False,
        )
        if summary.continued:
            pairs = ", ".join(f"{run_id} from {twin}" for run_id, twin in summary.continued.items())
            c.print(labelled("continued:", "bold", f"{len(summary.continued)} run(s) from the final checkpoints of the"
                             f" same runs at fewer episodes (run {pairs})"), highlight=False)
        for run_id, error in summary.failed.items():
            c.print(labelled(f"run {run_id} failed:", "red", error), highlight=False)
        if summary.interrupted:
            c.print(labelled("interrupted:", "yellow", "unfinished runs are marked 'interrupted'; rerun the same command"
                             " to resume"))
        return interrupted_or_failed_status(summary.interrupted, bool(summary.failed))


def interrupted_or_failed_status(interrupted: bool, failed: bool) -> int:
    """A command's exit status: 130 (128 + SIGINT, what a shell expects after Ctrl-C), 1 (something failed) or 0."""
    return 130 if interrupted else 1 if failed else 0
