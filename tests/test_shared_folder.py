"""A shared results folder others can write to: no link, FIFO or device planted at one of slackrl's names makes it
write, truncate or delete a file outside the folder, or hang. Each test keeps a victim file outside the folder
and checks it byte for byte."""

from __future__ import annotations

import errno
import os
import socket
import threading
from pathlib import Path

import matplotlib
import pytest
import torch

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402

from slackrl.errors import SlackrlError  # noqa: E402
from slackrl.experiments import Budget, Experiment  # noqa: E402
from slackrl.export import export  # noqa: E402
from slackrl.files import artifacts  # noqa: E402
from slackrl.files.atomic import read_small, write_atomic  # noqa: E402
from slackrl.files.shared_folder import check_storage_folder, place_marker  # noqa: E402
from slackrl.records import EpisodeEnded, RunFinished, RunStarted, TaskFacts  # noqa: E402
from slackrl.report import figures  # noqa: E402
from slackrl.store import StoreWriter, connect  # noqa: E402
from slackrl.store.prune import execute, plan_delete, plan_prune  # noqa: E402
from slackrl.sweep.scheduler import SweepOptions, run_experiment  # noqa: E402
from slackrl.train.checkpoint import MemberCheckpoint, save_checkpoint  # noqa: E402
from slackrl.train.policy import load_policy  # noqa: E402

VICTIM_BYTES = b"the victim's own content\n"
TINY = {"hidden": [16], "batch_size": 16, "learning_starts": 50, "checkpoint_every": 1}


@pytest.fixture
def victim(tmp_path) -> Path:
    """A file outside the results folder that nothing may change."""
    path = tmp_path / "outside" / "victim.txt"
    path.parent.mkdir()
    path.write_bytes(VICTIM_BYTES)
    return path


@pytest.fixture
def results(tmp_path) -> Path:
    folder = tmp_path / "results"
    folder.mkdir()
    return folder


def intact(victim: Path) -> bool:
    return victim.is_file() and not victim.is_symlink() and victim.read_bytes() == VICTIM_BYTES


# ----------------------------------------------------------------------------- writes
def test_an_atomic_write_replaces_links_at_its_names_and_writes_through_none(results, victim):
    path = results / "policies" / "slackrl-run-2.pt"
    path.parent.mkdir()
    artifacts.temporary_path(path).symlink_to(victim)  # the temporary name this process would use
    path.symlink_to(victim)
    write_atomic(path, b"policy bytes")
    assert intact(victim)
    assert not path.is_symlink() and path.read_bytes() == b"policy bytes"
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # the planted temporary entry is gone


def test_a_folder_planted_as_a_link_is_refused_unless_named(results, victim):
    (results / "policies").symlink_to(victim.parent, target_is_directory=True)
    with pytest.raises(SlackrlError, match="policies is a symbolic link") as exc:
        write_atomic(results / "policies" / "slackrl-run-1.pt", b"x")
    assert "\n" not in str(exc.value)
    assert sorted(victim.parent.iterdir()) == [victim] and intact(victim)
    write_atomic(results / "policies" / "named.txt", b"x", folder_named=True)  # the user chose that folder
    assert (victim.parent / "named.txt").read_bytes() == b"x"


def test_train_writes_its_policy_and_checkpoints_only_into_the_folder(results, victim, one_torch_thread):
    """Links at every temporary name this driver would use (it trains in-process with one worker)."""
    experiment = Experiment("share", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 2), overrides=TINY)
    (results / "policies").mkdir()
    (results / "checkpoints").mkdir()
    planted = [artifacts.policy_path(results, "slackrl-", 1)]
    planted += [artifacts.checkpoint_path(results, "slackrl-", 1, ep) for ep in (1, 2)]
    for path in planted:
        artifacts.temporary_path(path).symlink_to(victim)
    summary = run_experiment(experiment, str(results / "slackrl.db"),
                             SweepOptions(workers=1, device="cpu", results_dir=str(results), file_prefix="slackrl-"))
    assert summary.finished == [1]
    assert intact(victim)
    policy = artifacts.policy_path(results, "slackrl-", 1)
    assert policy.is_file() and not policy.is_symlink()
    assert load_policy(policy).task == experiment.tasks[0]  # a whole policy file, written where slackrl names it


def test_the_storage_probe_and_the_marker_write_through_no_link(results, victim):
    host, pid = socket.gethostname(), os.getpid()
    (results / f".slackrl-probe-{host}-{pid}").symlink_to(victim)
    check_storage_folder(str(results))
    marker = results / ".slackrl-sweep-abc"
    marker.symlink_to(victim)
    assert place_marker(results, "abc") == marker
    assert intact(victim)
    assert not marker.is_symlink() and marker.read_text() == f"{host}:{pid}\n"


@pytest.mark.parametrize("planted", ["fifo", "device"])
def test_a_fifo_or_a_device_named_like_a_marker_does_not_hang_train(results, planted):
    old = results / ".slackrl-sweep-0123456789abcdef"
    os.mkfifo(old) if planted == "fifo" else old.symlink_to("/dev/zero")
    done = threading.Event()
    worker = threading.Thread(target=lambda: (place_marker(results, "new"), done.set()), daemon=True)
    worker.start()
    worker.join(timeout=60)  # a guard against a hang, not a measurement: place_marker returns at once
    assert done.is_set()
    assert (results / ".slackrl-sweep-new").is_file()
    with pytest.raises(OSError, match="not a regular file|Too many levels"):
        read_small(old)


def test_a_full_disk_during_a_checkpoint_write_says_so_and_names_the_file(results, monkeypatch):
    """A file that accepts 4096 bytes and then reports ENOSPC, as a full disk does: torch.save alone turns that into
    a RuntimeError about stream positions."""
    from slackrl.files import atomic as atomicfile

    class FullDisk:
        def __init__(self, fh):
            self.fh, self.room = fh, 4096

        def write(self, data):
            if len(data) > self.room:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.room -= len(data)
            return self.fh.write(data)

        def __getattr__(self, name):
            return getattr(self.fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    real_fdopen = os.fdopen
    monkeypatch.setattr(atomicfile.os, "fdopen", lambda fd, mode: FullDisk(real_fdopen(fd, mode)))
    path = results / "checkpoints" / "slackrl-run-1-ep4.pt"
    with pytest.raises(OSError) as exc:
        save_checkpoint(path, MemberCheckpoint(1, "sweep", {"weights": torch.zeros(10_000)}, {}, 0, 0, 0.0, {}))
    assert exc.value.errno == errno.ENOSPC
    assert "No space left on device" in str(exc.value) and str(path) in str(exc.value)
    assert not list(path.parent.iterdir())  # no temporary file left


# ----------------------------------------------------------------------------- deletions
def finished_run(results: Path, victim: Path) -> tuple[str, int]:
    """A database with one finished run whose policy file is the run's own name; return (db, run id)."""
    db = str(results / "slackrl.db")
    conn = connect(db)
    writer = StoreWriter(conn, file_prefix="slackrl-", results_dir=results)
    experiment = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 2))
    (row,) = writer.register(experiment, experiment.runs(), {"Pendulum-v1": TaskFacts(1, "Other")})
    writer.write([RunStarted(row.run_id), RunFinished(row.run_id, policy=b"policy")])
    conn.close()
    return db, row.run_id


def test_prune_unlinks_a_planted_link_and_leaves_its_target(results, victim):
    db, _ = finished_run(results, victim)
    link = artifacts.policy_path(results, "slackrl-", 99)
    link.symlink_to(victim)
    conn = connect(db)
    plan = execute(conn, lambda c: plan_prune(c, None, results, "slackrl-"))
    conn.close()
    assert [Path(p).name for p, _ in plan.files] == [link.name]
    assert intact(victim) and not os.path.lexists(link)


def test_delete_of_a_run_whose_policy_is_a_link_leaves_the_target(results, victim):
    db, run_id = finished_run(results, victim)
    policy = artifacts.policy_path(results, "slackrl-", run_id)
    policy.unlink()
    policy.symlink_to(victim)
    conn = connect(db)
    plan = execute(conn, lambda c: plan_delete(c, [run_id], results, "slackrl-"))
    conn.close()
    assert [p for p, _ in plan.files] == [str(policy)]
    assert intact(victim) and not os.path.lexists(policy)


# ----------------------------------------------------------------------------- report and export outputs
def test_export_replaces_links_at_its_output_names(results, victim):
    db, _ = finished_run(results, victim)
    out = results / "export"
    out.mkdir()
    for name in ("runs", "episodes", "tests"):
        (out / f"{name}.csv").symlink_to(victim)
    written = export(db, "e", "csv", out)
    assert intact(victim)
    assert all(p.is_file() and not p.is_symlink() for p in written)
    assert (out / "runs.csv").read_text().startswith("run_id,")


def test_a_figure_replaces_a_link_at_its_name(results, victim):
    fig = Figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    (results / "fig2_returns.png").symlink_to(victim)
    (path,) = figures.save(fig, results / "fig2_returns", ["png"])
    assert intact(victim)
    assert not path.is_symlink() and path.read_bytes().startswith(b"\x89PNG")


def test_a_policy_arriving_for_a_linked_policies_folder_fails_its_run(results, victim):
    """The writer refuses the planted folder for that run alone: the run is failed with the reason, nothing is
    written through the link, and the batch's other records are stored."""
    db = str(results / "slackrl.db")
    conn = connect(db)
    writer = StoreWriter(conn, file_prefix="slackrl-", results_dir=results)
    experiment = Experiment("e", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 2))
    (row,) = writer.register(experiment, experiment.runs(), {"Pendulum-v1": TaskFacts(1, "Other")})
    (results / "policies").symlink_to(victim.parent, target_is_directory=True)
    writer.write([RunStarted(row.run_id),
                  EpisodeEnded(row.run_id, episode=0, env_step=200, episode_return=-1.5, length=200, wall_time=0.5),
                  RunFinished(row.run_id, policy=b"policy")])
    status, error = writer.outcome(row.run_id)
    (episodes,) = conn.execute("SELECT COUNT(*) FROM episodes").fetchone()
    conn.close()
    assert status == "failed" and "is a symbolic link" in error and episodes == 1
    assert sorted(victim.parent.iterdir()) == [victim] and intact(victim)
