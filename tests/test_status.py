"""`slackrl status`: claimed-but-waiting runs show as queued, rates are measured once updates run, and the
ETA counts the work queued runs still have."""

from __future__ import annotations

import math
import sqlite3

from typer.testing import CliRunner

from slackrl.cli import app
from slackrl.cli.status import run_progress
from tests.helpers import TINY


def test_queued_runs_and_their_eta(tmp_path):
    db = str(tmp_path / "s.db")
    tiny = [a.replace("learning_starts=50", "learning_starts=250") for a in TINY]  # episode 1 is random-action warm-up
    result = CliRunner().invoke(app, ["train", "--task", "Pendulum-v1", "--method", "sac", "--seed", "0", "--seed", "1",
                                      "--steps", "800", "--experiment", "st", "--db", db, *tiny])
    assert result.exit_code == 0, result.output
    conn = sqlite3.connect(db)
    with conn:  # run 2 as a driver leaves it just after claiming: owned, not started, nothing recorded
        conn.execute("DELETE FROM episodes WHERE run_id = 2")
        conn.execute("UPDATE runs SET status = 'running', started_at = NULL, finished_at = NULL WHERE run_id = 2")
        # run 1 three quarters done and still training, with known wall times: episode 1 (all warm-up) ends at
        # 0.5 s, episode 2 (its first 50 steps warm-up) at 1.5 s, episode 3 (all learning) at 3.5 s
        conn.execute("DELETE FROM episodes WHERE run_id = 1 AND env_step > 600")
        conn.execute("UPDATE episodes SET wall_time = CASE env_step WHEN 200 THEN 0.5 WHEN 400 THEN 1.5 "
                     "WHEN 600 THEN 3.5 END WHERE run_id = 1")
        conn.execute("UPDATE runs SET status = 'running', finished_at = NULL WHERE run_id = 1")
    conn.close()
    frame = run_progress(db, "st").set_index("run_id")
    assert frame.loc[1, "status"] == "running" and frame.loc[2, "status"] == "queued"
    # measured between the episodes that end after learning_starts: 200 steps in 2 s = 100 steps/s (from the
    # first episode's end it would be 400/3 = 133, from the start 600/3.5 = 171)
    assert math.isclose(frame.loc[1, "rate"], 100.0) and math.isnan(frame.loc[2, "rate"])
    assert math.isclose(frame.loc[1, "eta_s"], 2.0)  # 200 steps left at 100 steps/s
    assert math.isclose(frame.loc[2, "eta_s"], 8.0)  # the queued run: its task's measured rate, all 800 steps
    status = CliRunner().invoke(app, ["status", "--db", db])
    assert status.exit_code == 0
    # one run trains at a time here: 2 s + 8 s of work left; the queued run's own time is in parentheses
    assert "queued 1 · running 1" in status.output and "ETA 10s" in status.output and "(8s)" in status.output
