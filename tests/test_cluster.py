"""What a cluster needs, checked on one machine: policies that reach the driver inside their record, checkpoints on
--storage (checked by the driver and by every worker), resuming a restarted group from its own newest checkpoint,
the owner heartbeat on a timer, a database on a network filesystem refused, and Ray connection errors in one line.
The real multi-node cluster is tests/test_ray_cluster.py."""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import subprocess
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from slackrl import results
from slackrl.cli import app
from slackrl.config import build_config
from slackrl.errors import ConfigError, SlackrlError
from slackrl.experiments import Budget, Experiment
from slackrl.files import artifacts
from slackrl.files.shared_folder import check_storage_folder, place_marker
from slackrl.records import CheckpointSaved, EpisodeEnded, ListSink, RunFailed, RunFinished, RunStarted
from slackrl.store import StoreWriter, connect, filesystem
from slackrl.store.heartbeat import Heartbeat, beat
from slackrl.sweep.executors import connect_backend
from slackrl.train import tensorfile
from slackrl.train.checkpoint import load_checkpoint
from slackrl.train.policy import load_policy
from slackrl.train.trainer import GroupSpec, MemberSpec, train_group

runner = CliRunner()
TINY = {"hidden": [16], "batch_size": 16, "learning_starts": 50, "checkpoint_every": 1}
TINY_ARGS = ["--set", "hidden=[16]", "--set", "batch_size=16", "--set", "learning_starts=50", "--quiet",
             "--workers", "1", "--device", "cpu"]


def train_args(db: Path, *extra: str) -> list[str]:
    return ["train", "--task", "Pendulum-v1", "--method", "sac", "--steps", "200", "--db", str(db), *TINY_ARGS, *extra]


def one_line_error(result) -> str:
    """The CLI's error, checked to be one line starting 'error:' with no traceback."""
    text = result.output.strip()
    assert text.startswith("error:") and "Traceback" not in text and len(text.splitlines()) == 1, text
    return text


def closed_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- policies travel with their record
def test_the_writer_writes_the_policy_that_arrives_inside_the_finished_record(tmp_path, tiny_config, one_torch_thread):
    spec = GroupSpec("Pendulum-v1", tiny_config, Budget("steps", 60), (MemberSpec(1, "sac", 0),), str(tmp_path / "w"))
    sink = ListSink()
    train_group(spec, sink)
    (finished,) = sink.of_type(RunFinished)
    assert isinstance(finished.policy, bytes) and finished.policy_path is None
    assert not (tmp_path / "w" / "policies").exists()  # the worker wrote no file of its own

    driver = tmp_path / "driver"
    conn = connect(driver / "d.db")
    experiment = Experiment("p", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 60), overrides=TINY)
    (row,) = StoreWriter(conn).register(experiment, experiment.runs())
    writer = StoreWriter(conn, file_prefix="d-")
    writer.write([RunStarted(row.run_id), dataclasses.replace(finished, run_id=row.run_id)])
    (policy_path,) = conn.execute("SELECT policy_path FROM runs").fetchone()
    assert Path(policy_path) == (driver / "policies" / f"d-run-{row.run_id}.pt").absolute()
    assert Path(policy_path).read_bytes() == finished.policy
    assert load_policy(policy_path).task == "Pendulum-v1"
    conn.close()


def test_a_policy_that_cannot_be_written_fails_its_run_and_keeps_its_checkpoint(tmp_path):
    conn = connect(tmp_path / "d.db")
    experiment = Experiment("p", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 60), overrides=TINY)
    (row,) = StoreWriter(conn).register(experiment, experiment.runs())
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the results folder should be")
    ckpt = artifacts.checkpoint_path(tmp_path, "", row.run_id, 1)
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"checkpoint")
    writer = StoreWriter(conn, results_dir=blocked, storage=tmp_path)
    writer.write([RunStarted(row.run_id), CheckpointSaved(row.run_id, path=str(ckpt), episode=1),
                  RunFinished(row.run_id, policy=b"weights", episodes=2, env_steps=60)])
    status, error, checkpoint = conn.execute("SELECT status, error, checkpoint_path FROM runs").fetchone()
    assert status == "failed" and "its policy could not be written" in error and str(blocked) in error
    assert checkpoint == str(ckpt) and ckpt.is_file()  # --retry-failed resumes from it
    conn.close()


# ----------------------------------------------------------------------------- --storage
def test_storage_that_is_missing_a_file_a_url_or_unwritable_is_refused_before_the_database(tmp_path):
    db = tmp_path / "r" / "s.db"
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for storage, expected in [(tmp_path / "absent", "does not exist"), (a_file, "is not a folder"),
                              ("s3://bucket/x", "URLs are not supported")]:
        result = runner.invoke(app, train_args(db, "--storage", str(storage)))
        assert result.exit_code != 0, result.output
        assert expected in one_line_error(result) and "--storage" in result.output
        assert not db.exists()
    frozen = tmp_path / "frozen"
    frozen.mkdir()
    if os.geteuid() == 0:  # root writes anywhere: an immutable folder stands in for an unwritable one
        if subprocess.run(["chattr", "+i", str(frozen)], capture_output=True).returncode != 0:
            pytest.skip("chattr +i is not supported on this filesystem")
    else:
        frozen.chmod(0o555)
    try:
        with pytest.raises(ConfigError, match="is not writable"):
            check_storage_folder(str(frozen))
        result = runner.invoke(app, train_args(db, "--storage", str(frozen)))
        assert result.exit_code != 0 and "is not writable" in one_line_error(result)
        assert not db.exists()
    finally:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(frozen)], check=False)


def test_checkpoints_go_to_storage_and_policies_beside_the_database(tmp_path, monkeypatch):
    shared, home = tmp_path / "shared", tmp_path / "home"
    shared.mkdir()
    monkeypatch.chdir(tmp_path)
    seen: list[str] = []
    real = tensorfile.write_atomic

    def spy(path, content, *args, **kwargs):  # where every checkpoint goes (files are removed when the run finishes)
        if re.fullmatch(r".*run-\d+-ep\d+\.pt", Path(path).name):
            seen.append(str(Path(path).parent))
        return real(path, content, *args, **kwargs)

    monkeypatch.setattr(tensorfile, "write_atomic", spy)
    result = runner.invoke(app, ["train", "--task", "Pendulum-v1", "--method", "sac", "--episodes", "2", "--db",
                                 "home/s.db", "--storage", str(shared), "--set", "checkpoint_every=1", *TINY_ARGS])
    assert result.exit_code == 0, result.output
    assert seen and set(seen) == {str(shared / "checkpoints")}
    run = results.runs(str(home / "s.db")).iloc[0]
    assert Path(run.policy_path) == home.absolute() / "policies" / "s-run-1.pt" and Path(run.policy_path).is_file()
    assert run.node == socket.gethostname()
    assert list((shared / "checkpoints").iterdir()) == [] and [p.name for p in shared.iterdir()] == ["checkpoints"]


def test_a_worker_that_cannot_reach_storage_fails_every_member_at_once(tmp_path):
    config = build_config("sb3", {**TINY, "checkpoint_every": 1})
    members = (MemberSpec(1, "sac", 0), MemberSpec(2, "slack", 0))
    for storage, sweep, expected in [(tmp_path / "not-mounted", "", "is not a folder on node"),
                                     (tmp_path, "s1", "is not the driver's folder")]:
        sink = ListSink()
        train_group(GroupSpec("Pendulum-v1", config, Budget("episodes", 2), members, str(storage), "", sweep), sink)
        failed = sink.of_type(RunFailed)
        assert sorted(r.run_id for r in failed) == [1, 2] and sink.of_type(EpisodeEnded) == []
        assert all(expected in r.error and r.error.startswith("--storage") for r in failed)
    assert not (tmp_path / "not-mounted").exists()  # never created on the worker: it would hide a missing mount


# ----------------------------------------------------------------------------- a restarted group resumes
def test_a_restarted_group_resumes_from_the_newest_checkpoint_of_its_own_sweep_only(tmp_path, one_torch_thread):
    config = build_config("sb3", {**TINY, "checkpoint_every": 1})
    place_marker(tmp_path, "first")
    member = MemberSpec(1, "sac", 0)
    sink = ListSink()
    train_group(GroupSpec("Pendulum-v1", config, Budget("episodes", 3), (member,), str(tmp_path), "", "first"), sink)
    assert [r.episode for r in sink.of_type(CheckpointSaved)] == [1, 2]  # both files stay (no writer here)
    assert load_checkpoint(artifacts.checkpoint_path(tmp_path, "", 1, 2)).sweep == "first"

    def started_from(sweep: str, checkpoint: str | None = None) -> RunStarted:
        place_marker(tmp_path, sweep)
        out = ListSink()
        train_group(GroupSpec("Pendulum-v1", config, Budget("episodes", 3), (MemberSpec(1, "sac", 0, checkpoint),),
                              str(tmp_path), "", sweep), out)
        assert out.of_type(RunFinished), out.records
        return out.of_type(RunStarted)[0]

    again = started_from("first")  # Ray's retry of the same dispatch: the newest file it wrote
    assert again.resumed_from_episode == 2
    assert again.checkpoint == str(artifacts.checkpoint_path(tmp_path, "", 1, 2))
    fresh = started_from("second")  # another sweep: only what its driver named (here nothing)
    assert fresh.resumed_from_episode is None
    # a third sweep that names episode 1: episode 2's file (the second sweep's now) is not its own
    named = started_from("third", str(artifacts.checkpoint_path(tmp_path, "", 1, 1)))
    assert named.resumed_from_episode == 1


# ----------------------------------------------------------------------------- heartbeat on a timer
def test_the_heartbeat_refreshes_the_owners_running_runs_on_a_timer(tmp_path):
    db = tmp_path / "h.db"
    conn = connect(db)
    experiment = Experiment("h", ("Pendulum-v1",), ("sac", "slack"), (0, 1), Budget("steps", 60), overrides=TINY)
    rows = StoreWriter(conn).register(experiment, experiment.runs())
    old = "2000-01-01T00:00:00+00:00"
    owners = ["me:1", "me:1", "other:2", "me:1"]
    statuses = ["running", "running", "running", "finished"]
    for row, owner, status in zip(rows, owners, statuses):
        conn.execute("UPDATE runs SET owner = ?, status = ?, heartbeat_at = ? WHERE run_id = ?",
                     (owner, status, old, row.run_id))
    assert beat(conn, "nobody") == 0
    with Heartbeat(db, "me:1", interval=0.05):
        deadline = time.monotonic() + 30
        while conn.execute("SELECT COUNT(*) FROM runs WHERE heartbeat_at != ?", (old,)).fetchone()[0] < 2:
            assert time.monotonic() < deadline, "no heartbeat within 30 s"
            time.sleep(0.05)
    stamps = [r[0] for r in conn.execute("SELECT heartbeat_at FROM runs ORDER BY run_id")]
    assert stamps[0] != old and stamps[1] != old and stamps[2:] == [old, old]  # only my running runs
    conn.close()


def test_an_episode_no_longer_refreshes_the_heartbeat(tmp_path):
    conn = connect(tmp_path / "h.db")
    experiment = Experiment("h", ("Pendulum-v1",), ("sac",), (0,), Budget("steps", 60), overrides=TINY)
    (row,) = StoreWriter(conn).register(experiment, experiment.runs())
    writer = StoreWriter(conn)
    writer.write([RunStarted(row.run_id, node="n1")])
    conn.execute("UPDATE runs SET heartbeat_at = '2000-01-01T00:00:00+00:00'")
    writer.write([EpisodeEnded(row.run_id, episode=0, env_step=10, episode_return=-1.0, length=10, wall_time=0.1)])
    assert conn.execute("SELECT heartbeat_at, node FROM runs").fetchone() == ("2000-01-01T00:00:00+00:00", "n1")
    conn.close()


# ----------------------------------------------------------------------------- the database on a network filesystem
def test_statfs_reads_the_filesystem_type_that_stat_reports(tmp_path):
    for path in ("/", "/dev/shm", str(tmp_path)):
        if not Path(path).exists():
            continue
        expected = subprocess.run(["stat", "-f", "-c", "%t", path], capture_output=True, text=True)
        if expected.returncode != 0:
            pytest.skip("coreutils stat -f is not available")
        assert filesystem.statfs_type(path) == int(expected.stdout.strip(), 16), path
    assert filesystem.network_filesystem(tmp_path / "not" / "yet" / "s.db") is None  # the nearest existing folder


def test_a_database_on_a_network_filesystem_is_refused_unless_allowed(tmp_path, monkeypatch):
    monkeypatch.setattr(filesystem, "statfs_type", lambda path: 0x6969)  # NFS_SUPER_MAGIC
    db = tmp_path / "nfs" / "s.db"
    for command in (train_args(db), ["eval", "--db", str(db)]):
        if command[0] == "eval":
            db.parent.mkdir()
            db.write_bytes(b"")
        result = runner.invoke(app, command)
        assert result.exit_code != 0, result.output
        message = one_line_error(result)
        assert "network filesystem (nfs)" in message and "WAL" in message and "--allow-network-db" in message
        assert db.read_bytes() == b"" if command[0] == "eval" else not db.exists()  # nothing written
    db.unlink()
    allowed = runner.invoke(app, train_args(db, "--allow-network-db"))
    assert allowed.exit_code == 0, allowed.output
    assert results.runs(str(db)).status.tolist() == ["finished"]


# ----------------------------------------------------------------------------- Ray: connecting
def test_address_without_ray_backend_and_unknown_backend_are_refused(tmp_path):
    db = tmp_path / "s.db"
    result = runner.invoke(app, train_args(db, "--address", "auto"))
    assert result.exit_code != 0 and "only --backend ray" in one_line_error(result)
    with pytest.raises(ConfigError, match="expected 'local' or 'ray'"):
        connect_backend("dask")
    assert not db.exists()


def test_an_address_where_no_cluster_answers_fails_fast_in_one_line(tmp_path):
    pytest.importorskip("ray", reason="the ray extra is not installed")
    db = tmp_path / "s.db"
    address = f"127.0.0.1:{closed_port()}"
    started = time.monotonic()
    result = runner.invoke(app, train_args(db, "--backend", "ray", "--address", address))
    assert time.monotonic() - started < 60
    assert result.exit_code != 0, result.output
    assert f"--address {address}: no Ray cluster answers there" in one_line_error(result)
    assert not db.exists()


@pytest.mark.slow
def test_without_an_address_ray_starts_its_own_instance_whatever_is_recorded(monkeypatch):
    ray = pytest.importorskip("ray", reason="the ray extra is not installed")
    from slackrl.sweep.executors.ray_cluster import connect_ray

    if ray.is_initialized():
        ray.shutdown()
    # what a stopped head leaves behind: an address Ray would attach to when asked for address=None or 'auto'
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{closed_port()}")
    monkeypatch.setenv("RAY_worker_niceness", "0")
    try:
        connect_ray(None)  # ray.init(address=None) would try RAY_ADDRESS, and fail
        assert ray.get(ray.remote(lambda: 42).remote()) == 42
    finally:
        ray.shutdown()


def test_a_job_no_node_can_take_is_refused_instead_of_waiting_forever():
    from slackrl.sweep.executors.ray_cluster import check_feasible

    nodes = [{"Alive": True, "Resources": {"CPU": 1.0}}, {"Alive": False, "Resources": {"CPU": 8.0, "GPU": 1.0}},
             {"Alive": True, "Resources": {"CPU": 4.0, "GPU": 2.0}}]
    check_feasible(nodes, 1, 0, "h:1")
    check_feasible(nodes, 4, 1, "h:1")  # the third node
    with pytest.raises(SlackrlError, match=r"no node of the Ray cluster at h:1 offers 8 CPU for one job"):
        check_feasible(nodes, 8, 0, "h:1")  # only the dead node had 8
    with pytest.raises(SlackrlError, match=r"offers 1 CPU and 1 GPU .*nodes: 1 CPU/0 GPU\)"):
        check_feasible(nodes[:1], 1, 1, None)


def test_a_ray_job_asks_for_one_cpu_whatever_this_machine_has(monkeypatch):
    from slackrl.sweep.scheduler import worker_threads
    from slackrl.train import runtime

    monkeypatch.setattr(runtime, "usable_cpus", lambda: runtime.CpuAllowance(64, "core count"))
    assert worker_threads("ray", 1, "cpu")[0] == 1  # the cluster's nodes are not this machine
    assert worker_threads("local", 4, "cpu")[0] == 16 and worker_threads("local", 100, "cpu")[0] == 1
    assert worker_threads("local", 1, "cuda")[0] == 1
    assert worker_threads("ray", 1, "cpu", override=3) == (3, "1 worker(s) × 3 torch thread(s) (--threads 3)")


def test_a_new_sweep_removes_the_markers_of_dead_drivers_of_this_host_only(tmp_path):
    gone = subprocess.Popen(["true"])
    gone.wait()
    host = socket.gethostname()
    dead, live, foreign = (tmp_path / f".slackrl-sweep-{n}" for n in ("dead", "live", "foreign"))
    dead.write_text(f"{host}:{gone.pid}\n")
    live.write_text(f"{host}:{os.getpid()}\n")
    foreign.write_text(f"elsewhere-{host}:{gone.pid}\n")  # another host's pid cannot be checked from here
    mine = place_marker(tmp_path, "new")
    assert mine.read_text() == f"{host}:{os.getpid()}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([mine.name, live.name, foreign.name])
