"""The live view of a sweep: a rich progress bar over every claimed run's budget, and the final summary."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from slackrl.records import EpisodeEnded, RunFinished, RunRecord, RunStarted
from slackrl.store.writer import RunRow
from slackrl.sweep.scheduler import SweepSummary
from slackrl.terminal import labelled


class SweepProgress:
    """Advances by env steps (or episodes, for episode budgets) as records arrive."""

    def __init__(self, console: Console, enabled: bool = True) -> None:
        self.console, self.enabled = console, enabled
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[unit]}"),
            TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[latest]}", markup=False),
            console=console, disable=not enabled, transient=False,
        )
        self.bar = None
        self.runs: dict[int, RunRow] = {}
        self.done: dict[int, int] = {}
        self.episodes = 0

    def __enter__(self) -> "SweepProgress":
        self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.__exit__(*exc)

    def plan(self, rows: list[RunRow]) -> None:
        """Size the bar for the runs about to train."""
        self.runs = {r.run_id: r for r in rows}
        units = {r.spec.budget.unit for r in rows}
        unit = units.pop() if len(units) == 1 else "units"
        total = sum(r.spec.budget.amount for r in rows)
        self.bar = self.progress.add_task(f"training {len(rows)} runs", total=max(total, 1), unit=unit, latest="")

    def update(self, records: list[RunRecord]) -> None:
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
                latest = f"ep {self.episodes} · {row.spec.task} {row.spec.method}/s{row.spec.seed} R={record.episode_return:.1f}"
                self.progress.update(self.bar, advance=max(delta, 0), latest=latest)
            elif isinstance(record, RunFinished):  # a steps budget ends mid-episode: count the unrecorded tail
                delta = row.spec.budget.amount - self.done.get(record.run_id, 0)
                self.done[record.run_id] = row.spec.budget.amount
                self.progress.update(self.bar, advance=max(delta, 0))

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
        for run_id, error in summary.failed.items():
            c.print(labelled(f"run {run_id} failed:", "red", error), highlight=False)
        if summary.interrupted:
            c.print(labelled("interrupted:", "yellow", "unfinished runs are marked 'interrupted'; rerun the same command"
                             " to resume"))
        return interrupted_or_failed_status(summary.interrupted, bool(summary.failed))


def interrupted_or_failed_status(interrupted: bool, failed: bool) -> int:
    """A command's exit status: 130 (128 + SIGINT, what a shell expects after Ctrl-C), 1 (something failed) or 0."""
    return 130 if interrupted else 1 if failed else 0
