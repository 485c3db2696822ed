"""Without a terminal (a log file, CI, a batch job) training prints plain progress lines at a steady interval and per
finished run; on a terminal the rich bar; --quiet neither."""

from __future__ import annotations

import io

from rich.console import Console

from slackrl.cli.progress import SweepProgress
from slackrl.config import build_config
from slackrl.experiments import Budget, RunSpec
from slackrl.records import EpisodeEnded, RunFinished
from slackrl.store.writer import RunRow


class Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def rows() -> list[RunRow]:
    config = build_config("sb3")
    return [RunRow(i, RunSpec("p", "Pendulum-v1", "sac", i - 1, Budget("steps", 1000), config), "pending", None, None)
            for i in (1, 2)]


def episode(run_id: int, step: int) -> EpisodeEnded:
    return EpisodeEnded(run_id, episode=step // 200 - 1, env_step=step, episode_return=-150.0, length=200)


def planned() -> tuple[io.StringIO, Clock, SweepProgress]:
    """A non-terminal progress with a hand-moved clock and no ticker thread, planned for ``rows()``."""
    out, clock = io.StringIO(), Clock()
    progress = SweepProgress(Console(file=out, width=200), interval=30.0, clock=clock, ticker=False)
    progress.plan(rows())
    return out, clock, progress


def test_plain_lines_every_interval_and_per_finished_run_when_not_a_terminal():
    out, clock, progress = planned()
    with progress:
        clock.now += 10
        progress.update([episode(1, 200)])  # 10 s after the first line: nothing yet
        assert out.getvalue().count("\n") == 1
        clock.now += 25  # 35 s in: a line, 200 of 2000 steps done at 200 steps per 35 s
        progress.update([episode(1, 400), episode(2, 200)])
        clock.now += 5
        progress.update([RunFinished(1)])  # run 1's unrecorded tail counts: 1000 + 200 of 2000
    lines = out.getvalue().splitlines()
    assert lines[0] == "training 2 runs: 0/2000 steps (0%) · 0 finished · elapsed 0m00s · ETA ?"
    # 600 of 2000 steps in 35 s: 1400 more take 35 · 1400 / 600 = 81.7 s
    assert lines[1] == ("training 2 runs: 600/2000 steps (30%) · 0 finished · elapsed 0m35s · ETA 1m22s"
                        " · ep 3 · Pendulum-v1 sac/s1 R=-150.0")
    assert lines[2].startswith("training 2 runs: 1200/2000 steps (60%) · 1 finished · elapsed 0m40s · ETA 0m27s"
                               " · run 1 finished (Pendulum-v1 sac seed 0)")
    assert len(lines) == 3 and "\x1b" not in out.getvalue()  # no bar, no terminal control codes


def test_a_line_keeps_coming_while_no_record_arrives():
    out, clock, progress = planned()
    with progress:
        clock.now += 29
        progress.tick()  # not yet
        clock.now += 2
        progress.tick()  # 31 s without a record: the line anyway
        progress.tick()  # and not twice
    lines = out.getvalue().splitlines()
    assert lines[1:] == ["training 2 runs: 0/2000 steps (0%) · 0 finished · elapsed 0m31s · ETA ?"]
    ticking = SweepProgress(Console(file=io.StringIO()), interval=30.0)
    with ticking:  # the thread that calls tick() runs while the sweep does, and stops with it
        assert ticking._ticker.is_alive()
    assert not ticking._ticker.is_alive()


def test_quiet_prints_nothing_and_a_terminal_gets_the_bar_not_lines():
    quiet = io.StringIO()
    with SweepProgress(Console(file=quiet), enabled=False) as progress:
        progress.plan(rows())
        progress.update([RunFinished(1)])
    assert quiet.getvalue() == ""
    terminal = SweepProgress(Console(file=io.StringIO(), force_terminal=True))
    assert not terminal.lines and not terminal.progress.disable
