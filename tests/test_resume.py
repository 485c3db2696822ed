"""Reliability: SIGKILLed sweeps resume exactly, repeated driver kills, records lost in flight, two drivers on one
database, run claiming, and checkpoint clean-up.

The training subprocesses run `python -m slackrl.cli train` in their own session, so a test can SIGKILL the
driver alone (what an OOM killer or a lost node does) and still clean up any worker it left behind.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import os
import random
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from slackrl.cli import app
from slackrl.experiments import Budget, Experiment
from slackrl.records import CheckpointSaved, EpisodeEnded, Record, RunFinished, RunRecord, RunStarted
from slackrl.store import StoreWriter, connect
from slackrl.store.heartbeat import owner_alive
from slackrl.sweep.scheduler import SweepOptions, plan_groups, run_experiment
from slackrl.train.checkpoint import load_checkpoint
from slackrl.train.policy import load_policy
from slackrl.train.trainer import train_group
from tests.dbcheck import check_db, integrity, read_episodes, read_runs
from tests.helpers import GATED_TASK, TIMEOUT, Trainer, wait_for, write_config
from tests.processes import session_processes

TINY = {"hidden": [32, 32], "batch_size": 32, "learning_starts": 50, "checkpoint_every": 1}


# ----------------------------------------------------------------------------- database helpers
def finished_rows(db: Path) -> dict[int, list[tuple]]:
    episodes = read_episodes(db)
    return {r: episodes.get(r, []) for r, run in read_runs(db).items() if run["status"] == "finished"}


# ----------------------------------------------------------------------------- process helpers
@pytest.fixture
def trainers(tmp_path):
    started: list[Trainer] = []

    def start(args: list[str], env: dict[str, str] | None = None, name: str = "train") -> Trainer:
        trainer = Trainer(tmp_path, args, env, name)
        started.append(trainer)
        return trainer

    yield start
    for trainer in started:
        trainer.cleanup()


def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def rerun_finishes_the_sweep(trainers, args: list[str], db: Path, finished_before: dict[int, list[tuple]],
                             episodes_per_run: int) -> None:
    """Rerun the same command: all four runs finish with full curves, and runs finished before keep their rows."""
    final = trainers(args, name="rerun")
    assert final.wait() == 0, final.output()
    runs = read_runs(db)
    episodes = check_db(db)
    assert len(runs) == 4 and all(run["status"] == "finished" for run in runs.values())
    for run_id, rows in finished_before.items():
        assert episodes[run_id] == rows, f"finished run {run_id} was touched by the rerun"
    assert all(len(episodes[r]) == episodes_per_run for r in runs)

# ----------------------------------------------------------------------------- SIGKILL and resume
@pytest.mark.slow
def test_sigkilled_sweep_resumes_without_touching_finished_runs(tmp_path, trainers):
    config = write_config(tmp_path / "exp.toml", "kill", ["Pendulum-v1"], ["sac", "slack"], [0, 1], 2, 1)
    db = tmp_path / "r" / "kill.db"
    args = ["-e", "kill", "--config", str(config), "--db", str(db), "-w", "1", "-g", "2"]  # two groups, one by one
    first = trainers(args)

    def some_finished_and_one_in_progress():
        runs, episodes = read_runs(db), read_episodes(db)
        done = [r for r, run in runs.items() if run["status"] == "finished"]
        partial = [r for r, run in runs.items() if run["status"] == "running" and episodes.get(r)]
        return done and partial

    wait_for(some_finished_and_one_in_progress, "a finished run and a partial one", first.proc, log=first.log)
    first.kill_driver()
    before_runs, before = read_runs(db), finished_rows(db)
    unfinished = [r for r, run in before_runs.items() if run["status"] != "finished"]
    assert before and unfinished, "the kill must land mid-sweep"
    assert all(before_runs[r]["status"] in ("running", "pending") for r in unfinished)
    assert integrity(db) == "ok"

    second = trainers(args)
    assert second.wait() == 0, second.output()
    assert f"skipped {len(before)} finished" in second.output()
    runs = read_runs(db)
    episodes = check_db(db)
    assert all(run["status"] == "finished" for run in runs.values())
    for run_id, rows in before.items():
        assert episodes[run_id] == rows, f"finished run {run_id} was touched by the rerun"
    for run_id in runs:
        assert len(episodes[run_id]) == 2 and [r[4] for r in episodes[run_id]] == [200, 200]
    assert sorted(p.name for p in (db.parent / "checkpoints").glob("*")) == []


@pytest.mark.slow
def test_resumed_run_equals_uninterrupted_run(tmp_path, trainers):
    """SIGKILL after a checkpoint, resume: the curve is contiguous and equal to an uninterrupted run's."""
    config = write_config(tmp_path / "exp.toml", "same", ["Pendulum-v1"], ["sac", "slack"], [7], 4, 2)
    db_clean, db_killed = tmp_path / "clean" / "c.db", tmp_path / "killed" / "k.db"
    base = ["-e", "same", "--config", str(config), "-w", "1", "-g", "2"]
    clean = trainers([*base, "--db", str(db_clean)], name="clean")  # runs alongside the interrupted one
    killed = trainers([*base, "--db", str(db_killed)], name="killed")

    def checkpoint_and_rows_past_it():
        runs, episodes = read_runs(db_killed), read_episodes(db_killed)
        if len(runs) != 2 or any(run["status"] != "running" for run in runs.values()):
            return False
        # every member has a checkpoint and at least one episode row after it (which the resume must redo)
        return all(run["checkpoint_episode"] and len(episodes.get(r, [])) > run["checkpoint_episode"]
                   for r, run in runs.items())

    wait_for(checkpoint_and_rows_past_it, "a checkpoint with episodes after it", killed.proc, log=killed.log)
    killed.kill_driver()
    assert integrity(db_killed) == "ok"
    assert all(Path(run["checkpoint_path"]).is_file() for run in read_runs(db_killed).values())

    resumed = trainers([*base, "--db", str(db_killed)], name="resumed")
    assert resumed.wait() == 0, resumed.output()
    assert clean.wait() == 0, clean.output()
    clean_eps, killed_eps = check_db(db_clean), check_db(db_killed)
    clean_runs, killed_runs = read_runs(db_clean), read_runs(db_killed)
    by_key = lambda runs: {(run["method"], run["seed"]): r for r, run in runs.items()}  # noqa: E731
    assert by_key(clean_runs).keys() == by_key(killed_runs).keys() == {("sac", 7), ("slack", 7)}
    columns = slice(1, 13)  # episode .. delta_loss (everything but the wall time)
    for key, clean_id in by_key(clean_runs).items():
        a = np.array([r[columns] for r in clean_eps[clean_id]], dtype=float)
        b = np.array([r[columns] for r in killed_eps[by_key(killed_runs)[key]]], dtype=float)
        assert a.shape == b.shape == (4, 12)
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=f"{key} diverged after resume")
    assert all(run["status"] == "finished" for run in killed_runs.values())


@pytest.mark.slow
def test_driver_killed_repeatedly_at_random_points(tmp_path, trainers):
    """SIGKILL the driver of a local-pool sweep several times; its workers must exit; then finish it."""
    episodes_per_run = 6  # enough work that a fast machine cannot finish the sweep between kills
    config = write_config(tmp_path / "exp.toml", "many", ["Pendulum-v1"], ["sac", "slack"], [0, 1], episodes_per_run, 1)
    db = tmp_path / "r" / "many.db"
    args = ["-e", "many", "--config", str(config), "--db", str(db), "-w", "2", "-g", "2"]
    rng = random.Random(20240611)
    # kill points in a random order: as soon as the runs are claimed (the workers are still starting), or
    # after 1 or 2 new episode rows; each plus a random delay of up to half a second
    kill_points = rng.sample([0, 1, 2], 3)
    finished_seen: dict[int, list[tuple]] = {}
    kills = 0
    for attempt, need in enumerate(kill_points):
        trainer = trainers(args, name=f"attempt{attempt}")
        rows_before = sum(len(v) for v in read_episodes(db).values())

        def reached():
            if trainer.proc.poll() is not None:
                return trainer.proc.returncode == 0  # it finished the whole sweep first: handled below
            runs = read_runs(db)
            claimed = runs and all(run["status"] in ("running", "finished") for run in runs.values()) and any(
                run["owner"] and run["owner"].endswith(f":{trainer.proc.pid}") for run in runs.values())
            return claimed and sum(len(v) for v in read_episodes(db).values()) >= rows_before + need

        wait_for(reached, f"kill point {attempt}", trainer.proc, log=trainer.log)
        time.sleep(rng.uniform(0.0, 0.5))
        if trainer.proc.poll() is not None:
            break  # the sweep finished before this kill point
        trainer.kill_driver()
        kills += 1
        wait_for(lambda: not session_processes(trainer.sid), "the orphaned workers to exit", timeout=60)
        check_db(db)
        now_finished = finished_rows(db)
        for run_id, rows in finished_seen.items():
            assert now_finished.get(run_id) == rows, f"finished run {run_id} changed after kill {attempt}"
        finished_seen = now_finished
    assert kills >= 2, "the sweep must have been killed several times"

    rerun_finishes_the_sweep(trainers, args, db, finished_seen, episodes_per_run)
    assert sorted(p.name for p in (db.parent / "checkpoints").glob("*")) == []  # stale checkpoints of killed drivers are gone too


@pytest.mark.slow
def test_ctrl_c_stops_a_pool_sweep_cleanly_and_a_rerun_finishes_it(tmp_path, trainers):
    """Ctrl-C on a two-worker sweep (SIGINT to the whole process group, as a terminal sends it): the driver stops its
    workers, marks what was training 'interrupted', exits 130 with nothing left running; a rerun finishes it."""
    episodes_per_run = 6
    config = write_config(tmp_path / "exp.toml", "ctrlc", [GATED_TASK], ["sac", "slack"], [0, 1], episodes_per_run, 1)
    db = tmp_path / "r" / "ctrlc.db"
    args = ["-e", "ctrlc", "--config", str(config), "--db", str(db), "-w", "2", "-g", "1"]  # four groups, two at a time
    gate = tmp_path / "gate"
    # the first two runs hold in their second episode, past the checkpoint of their first, until the gate opens:
    # the interrupt reaches a sweep with work left whatever the machine's speed
    first = trainers(args, {"SLACKRL_TEST_GATE": str(gate), "SLACKRL_TEST_GATE_STEP": "300"})

    def two_runs_past_a_checkpoint():
        runs = read_runs(db)
        return sum(run["status"] == "running" and (run["checkpoint_episode"] or 0) >= 1 for run in runs.values()) >= 2

    wait_for(two_runs_past_a_checkpoint, "two runs training past a checkpoint", first.proc, log=first.log)
    wait_for(lambda: Path(f"{gate}.waiting").exists(), "a run to reach the gate", first.proc, log=first.log)
    os.killpg(first.sid, signal.SIGINT)
    time.sleep(0.5)  # the driver sets its stop event first; then the held runs step on and see it
    gate.touch()
    assert first.wait(60) == 130, first.output()
    assert "interrupted" in first.output()
    wait_for(lambda: not session_processes(first.sid), "the workers to exit", timeout=60)
    assert integrity(db) == "ok"
    runs = read_runs(db)
    assert not any(run["status"] == "running" or run["owner"] for run in runs.values()), runs
    interrupted = [r for r, run in runs.items() if run["status"] == "interrupted"]
    assert len(interrupted) >= 2 and sum(bool(runs[r]["checkpoint_path"]) for r in interrupted) >= 2  # resumable
    before = finished_rows(db)

    rerun_finishes_the_sweep(trainers, args, db, before, episodes_per_run)


def test_records_lost_in_flight_resume_from_the_recorded_checkpoint(tmp_path, one_torch_thread):
    """A worker saved a checkpoint whose record (and an earlier episode's) never reached the database, as when
    the driver dies with records still queued: the resume must start from the checkpoint the database knows."""
    experiment = Experiment("inflight", ("Pendulum-v1",), ("slack",), (3,), Budget("episodes", 3), overrides=TINY,
                            test_episodes=2)
    db = tmp_path / "inflight.db"
    conn = connect(db)
    writer = StoreWriter(conn)
    rows = writer.register(experiment, experiment.runs())
    dead_owner = f"{socket.gethostname()}:{dead_pid()}"
    claimed = writer.claim(rows, dead_owner).runs
    (group,) = plan_groups(claimed, 1, str(tmp_path))
    stop = threading.Event()
    emitted: list[RunRecord] = []

    class Sink:
        def emit(self, record: RunRecord) -> None:
            emitted.append(record)
            if isinstance(record, CheckpointSaved) and record.episode == 2:
                stop.set()  # the worker goes on no further

    train_group(group, Sink(), "cpu", stop)
    kinds = [(r.wire_kind, getattr(r, "episode", None)) for r in emitted]
    assert kinds[:5] == [("started", None), ("episode", 0), ("checkpoint", 1), ("episode", 1), ("checkpoint", 2)]
    lost_episode_1 = emitted[3]
    writer.write(emitted[:3])  # the driver got 'started', episode 0 and the first checkpoint, then died
    conn.close()
    assert read_runs(db)[group.members[0].run_id]["checkpoint_episode"] == 1

    summary = run_experiment(experiment, str(db), SweepOptions(workers=1, device="cpu", results_dir=str(tmp_path)))
    assert summary.trained == [group.members[0].run_id] and summary.failed == {}
    episodes = check_db(db)[group.members[0].run_id]
    assert len(episodes) == 3
    assert episodes[1][3] == lost_episode_1.episode_return  # episode 1 redone exactly, from the checkpoint at 1
    assert read_runs(db)[group.members[0].run_id]["status"] == "finished"
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("*")) == []


def test_writer_checkpoint_bookkeeping(tmp_path):
    """The database names a checkpoint file only while it exists; superseded files go after COMMIT; a retried job
    that starts again from its first checkpoint finds it; a finished run leaves no checkpoint behind."""
    experiment = Experiment("book", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 9), overrides=TINY)
    conn = connect(tmp_path / "book.db")
    writer = StoreWriter(conn)
    (row,) = writer.register(experiment, experiment.runs())
    rid = row.run_id
    folder = tmp_path / "checkpoints"
    folder.mkdir()

    def ckpt(episode: int) -> str:
        path = folder / f"run-{rid}-ep{episode}.pt"
        path.write_bytes(b"state")
        return str(path)

    def episode(i: int) -> EpisodeEnded:
        return EpisodeEnded(rid, episode=i, env_step=10 * (i + 1), episode_return=-float(i), length=10, wall_time=1.0)

    def stored() -> tuple:
        return conn.execute("SELECT checkpoint_path, checkpoint_episode FROM runs WHERE run_id = ?", (rid,)).fetchone()

    c2 = ckpt(2)
    writer.write([CheckpointSaved(rid, path=c2, episode=2)])
    # a session resumes from episode 2, then saves at 4 and 6: 4 is superseded, 2 (where it started) stays
    writer.write([RunStarted(rid, resumed_from_episode=2, checkpoint=c2, env_steps=20),
                  *[episode(i) for i in range(4)]])
    c4 = ckpt(4)
    writer.write([CheckpointSaved(rid, path=c4, episode=4), episode(4), episode(5)])
    c6 = ckpt(6)
    writer.write([CheckpointSaved(rid, path=c6, episode=6)])
    assert stored() == (c6, 6)
    assert Path(c2).exists() and not Path(c4).exists() and Path(c6).exists()
    # a batch that fails rolls back and deletes nothing
    c8 = ckpt(8)
    with pytest.raises(ValueError, match="not a record: Record"):
        writer.write([CheckpointSaved(rid, path=c8, episode=8), Record("no-such-kind", rid)])
    assert stored() == (c6, 6) and Path(c6).exists()
    # the job is retried from its first checkpoint (episode 2): rows from 2 on go, and the database names c2 again
    writer.write([RunStarted(rid, resumed_from_episode=2, checkpoint=c2, env_steps=20)])
    assert stored() == (c2, 2)
    assert Path(c2).exists() and not Path(c6).exists()
    assert [r[0] for r in conn.execute("SELECT episode FROM episodes WHERE run_id = ?", (rid,))] == [0, 1]
    # finishing removes the recorded file, the start file and stale unrecorded saves (c8, and a half-written one)
    (folder / f".run-{rid}-ep6.pt.4242.tmp").write_bytes(b"half")
    (folder / f"run-{rid}1-ep2.pt").write_bytes(b"run {rid}1")
    c4 = ckpt(4)
    writer.write([CheckpointSaved(rid, path=c4, episode=4),
                  RunFinished(rid, policy_path=str(tmp_path / "p.pt"), episodes=9, env_steps=90)])
    assert stored() == (None, None)
    assert sorted(p.name for p in folder.iterdir()) == [f"run-{rid}1-ep2.pt"]  # another run's
    conn.close()


# ----------------------------------------------------------------------------- two drivers on one database
@pytest.mark.slow
def test_two_drivers_on_one_database_never_share_a_run(tmp_path, trainers):
    """Two `slackrl train` at once: one claims every run, the other says they are busy and trains nothing."""
    db = tmp_path / "r" / "two.db"
    gate = tmp_path / "gate"
    args = ["--task", GATED_TASK, "--method", "sac", "--seed", "0", "--seed", "1", "--episodes", "2",
            "--set", "hidden=[32, 32]", "--set", "batch_size=32", "--set", "learning_starts=50",
            "--experiment", "two", "--db", str(db), "-w", "1", "-g", "2"]
    env = {"SLACKRL_TEST_GATE": str(gate)}  # the trainer that claims the runs holds at step 100 until the gate opens
    a, b = trainers(args, env, "a"), trainers(args, env, "b")

    def one_exited():
        return [t for t in (a, b) if t.proc.poll() is not None]

    (loser,) = wait_for(one_exited, "one of the two drivers to give way", timeout=TIMEOUT)
    winner = b if loser is a else a
    assert winner.proc.poll() is None, "the winner is held at the gate"
    assert loser.proc.returncode == 0, loser.output()
    out = loser.output()
    assert "trained 0" in out and "2 being trained by another process" in out, out
    runs = read_runs(db)
    assert len(runs) == 2
    assert {run["owner"] for run in runs.values()} == {f"{socket.gethostname()}:{winner.proc.pid}"}
    assert all(run["status"] == "running" for run in runs.values())
    wait_for(lambda: Path(f"{gate}.waiting").exists(), "the winner to reach the gate", winner.proc, log=winner.log)
    gate.touch()
    assert winner.wait() == 0, winner.output()
    assert "trained 2" in winner.output()
    episodes = check_db(db)
    assert all(run["status"] == "finished" and run["owner"] is None for run in read_runs(db).values())
    assert sorted(len(rows) for rows in episodes.values()) == [2, 2]


def test_a_claim_respects_live_owners(tmp_path):
    experiment = Experiment("claim", ("Pendulum-v1",), ("sac",), tuple(range(7)), Budget("steps", 100), overrides=TINY)
    db = tmp_path / "claim.db"
    conn = connect(db)
    writer = StoreWriter(conn)
    rows = writer.register(experiment, experiment.runs())
    ids = [r.run_id for r in rows]
    host = socket.gethostname()
    old = (dt.datetime.now(dt.timezone.utc) - dt.timedelta(hours=2)).isoformat(timespec="seconds")
    fresh = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    missing = str(tmp_path / "gone.pt")
    live_ckpt = tmp_path / "live.pt"
    live_ckpt.write_bytes(b"x")
    states = {
        ids[0]: ("pending", None, None, None),
        ids[1]: ("running", f"{host}:{os.getpid()}", fresh, None),  # this very process: alive
        ids[2]: ("running", f"{host}:{dead_pid()}", fresh, str(live_ckpt)),  # its driver died: take it, keep its checkpoint
        ids[3]: ("finished", None, None, None),
        ids[4]: ("failed", None, None, missing),
        ids[5]: ("running", "elsewhere.invalid:123", fresh, None),  # another host, fresh heartbeat: alive
        ids[6]: ("running", "elsewhere.invalid:456", old, None),  # another host, stale heartbeat: gone
    }
    for run_id, (status, owner, heartbeat, ckpt) in states.items():
        conn.execute("UPDATE runs SET status = ?, owner = ?, heartbeat_at = ?, checkpoint_path = ?, checkpoint_episode = ?"
                     " WHERE run_id = ?", (status, owner, heartbeat, ckpt, 3 if ckpt else None, run_id))
    assert owner_alive(None, None) is False
    assert owner_alive(f"{host}:{os.getpid()}", None) is True
    assert owner_alive(f"{host}:{dead_pid()}", fresh) is False
    assert owner_alive("elsewhere.invalid:1", fresh) is True and owner_alive("elsewhere.invalid:1", old) is False
    assert owner_alive("elsewhere.invalid:1", None) is False

    me = f"{host}:{os.getpid()}"
    summary = writer.claim(rows, me)
    claimed = {r.run_id: r for r in summary.runs}
    assert sorted(claimed) == [ids[0], ids[2], ids[6]]
    assert claimed[ids[2]].checkpoint_path == str(live_ckpt) and claimed[ids[2]].checkpoint_episode == 3
    assert (summary.skipped_finished, summary.skipped_failed, summary.busy_elsewhere) == (1, 1, 2)
    stored = read_runs(db)
    assert all(stored[r]["status"] == "running" and stored[r]["owner"] == me for r in claimed)
    assert stored[ids[5]]["owner"] == "elsewhere.invalid:123"  # a live owner's run is left alone

    # a second driver now finds everything it could train owned by a live process
    again = writer.claim(rows, f"{host}:{os.getpid()}x")
    assert again.runs == []
    assert again.busy_elsewhere == 5 and again.skipped_finished == 1 and again.skipped_failed == 1
    # --retry-failed takes the failed run; its vanished checkpoint is forgotten so it trains from scratch
    (retried,) = writer.claim(rows, me, retry_failed=True).runs
    assert retried.run_id == ids[4] and retried.checkpoint_path is None
    assert read_runs(db)[ids[4]]["checkpoint_path"] is None
    conn.close()


# ----------------------------------------------------------------------------- checkpoint clean-up
def test_a_longer_budget_continues_a_run_that_kept_its_final_checkpoint(tmp_path, one_torch_thread):
    def experiment(episodes: int) -> Experiment:
        return Experiment("grow", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", episodes), overrides=TINY,
                          test_episodes=2)

    def curve(db: Path, run_id: int) -> list[tuple]:  # every column the training writes but its wall time
        with sqlite3.connect(db) as conn:
            return conn.execute("SELECT episode, env_step, episode_return, length, log_pi, action_norm, alpha,"
                                " critic_loss, actor_loss, alpha_loss FROM episodes WHERE run_id = ? ORDER BY episode",
                                (run_id,)).fetchall()

    straight = tmp_path / "straight"  # four episodes in one go: the reference
    (reference,) = run_experiment(experiment(4), str(straight / "db.sqlite"),
                                  SweepOptions(workers=1, device="cpu", results_dir=str(straight))).finished
    grown = tmp_path / "grown"
    options = SweepOptions(workers=1, device="cpu", results_dir=str(grown), keep_checkpoints=True)
    (short,) = run_experiment(experiment(2), str(grown / "db.sqlite"), options).finished
    longer = run_experiment(experiment(4), str(grown / "db.sqlite"), dataclasses.replace(options, keep_checkpoints=False))
    (continued,) = longer.finished
    assert longer.continued == {continued: short}
    assert len(curve(grown / "db.sqlite", continued)) == 4
    assert curve(grown / "db.sqlite", continued) == curve(straight / "db.sqlite", reference)
    runs, reference_run = read_runs(grown / "db.sqlite"), read_runs(straight / "db.sqlite")[reference]
    ours, theirs = load_policy(runs[continued]["policy_path"]).actor, load_policy(reference_run["policy_path"]).actor
    for (name, value), other in zip(ours.state_dict().items(), theirs.state_dict().values()):
        torch.testing.assert_close(value, other, rtol=0, atol=0, msg=name)
    # the shorter run keeps its final checkpoint; the continued run's copy went when it finished (not kept)
    assert Path(runs[short]["checkpoint_path"]).is_file() and runs[short]["checkpoint_episode"] == 2
    assert runs[continued]["checkpoint_path"] is None
    assert sorted((grown / "checkpoints").glob("*")) == [Path(runs[short]["checkpoint_path"])]


def test_checkpoints_removed_when_a_run_finishes_unless_kept(tmp_path, one_torch_thread):
    experiment = Experiment("ck", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 2), overrides=TINY,
                            test_episodes=2)
    existed = []

    def watch(records: list[RunRecord]) -> None:
        existed.extend((r.path, Path(r.path).is_file()) for r in records if isinstance(r, CheckpointSaved))

    plain = tmp_path / "plain"
    summary = run_experiment(experiment, str(plain / "db.sqlite"),
                             SweepOptions(workers=1, device="cpu", results_dir=str(plain)), on_records=watch)
    assert summary.finished == summary.trained and len(summary.finished) == 1
    assert len(existed) == 1 and existed[0][1], "a checkpoint is written at episode 1"
    assert not Path(existed[0][0]).exists()
    (run,) = read_runs(plain / "db.sqlite").values()
    assert run["status"] == "finished" and run["checkpoint_path"] is None and run["checkpoint_episode"] is None
    assert sorted((plain / "checkpoints").glob("*")) == []
    assert Path(run["policy_path"]).is_file()

    kept = tmp_path / "kept"
    args = [
        "train", "--task", "Pendulum-v1", "--method", "sac", "--seed", "0", "--episodes", "2", "--experiment", "ck",
        "--set", "hidden=[32, 32]", "--set", "batch_size=32", "--set", "learning_starts=50", "--set", "checkpoint_every=1",
        "--db", str(kept / "db.sqlite"), "--workers", "1", "--device", "cpu", "--quiet", "--keep-checkpoints",
    ]
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    (run,) = read_runs(kept / "db.sqlite").values()
    assert run["status"] == "finished"
    assert run["checkpoint_episode"] == 2 and Path(run["checkpoint_path"]).is_file()  # its final state, not episode 1's
    assert Path(run["checkpoint_path"]).parent == kept / "checkpoints"
    assert sorted((kept / "checkpoints").glob("*")) == [Path(run["checkpoint_path"])]
    final = load_checkpoint(run["checkpoint_path"])  # the state the policy was taken from
    assert final.episodes == 2
    policy = load_policy(run["policy_path"]).actor.state_dict()
    assert final.learner["actor"].keys() == policy.keys()
    for name, saved in final.learner["actor"].items():
        torch.testing.assert_close(saved, policy[name][0], rtol=0, atol=0)
    # the same run at three episodes continues from it, and says so
    flags = [a for a in args if a != "--keep-checkpoints"]
    flags[flags.index("--episodes") + 1] = "3"
    longer = CliRunner().invoke(app, flags, catch_exceptions=False)
    assert longer.exit_code == 0, longer.output
    (new_id,) = set(read_runs(kept / "db.sqlite")) - {run["run_id"]}
    assert f"continued: 1 run(s) from the final checkpoints of the same runs at fewer episodes (run {new_id} from" \
           f" {run['run_id']})" in " ".join(longer.output.split())
