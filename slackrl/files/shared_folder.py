"""The storage folder (``--storage``): where workers write checkpoints, a folder every node of a cluster mounts.

The driver checks the folder before anything is written to the database and leaves a marker file in it for the
sweep; a worker checks that it sees the marker (the same folder as the driver, not a local folder of the same
name) and can write there before it trains, so that a node without the shared mount fails its runs at once.
Torch-free: the scheduler (driver) and the trainer (worker) both use it.
"""

from __future__ import annotations

import contextlib
import os
import socket
import tempfile
from pathlib import Path

from slackrl.errors import ConfigError, SlackrlError
from slackrl.files.artifacts import CHECKPOINTS
from slackrl.files.atomic import own_folder, read_small, write_atomic
from slackrl.files.processes import pid_alive


def check_storage_folder(storage: str) -> Path:
    """The absolute path of an existing, writable ``--storage`` folder; ConfigError naming what is wrong."""
    if "://" in storage:
        raise ConfigError(f"--storage {storage}: URLs are not supported; mount the store on every node and pass"
                          " its folder path")
    path = Path(storage).expanduser().absolute()
    if not path.exists():
        raise ConfigError(f"--storage {storage} does not exist (create it, on a folder every node mounts)")
    if not path.is_dir():
        raise ConfigError(f"--storage {storage} is not a folder")
    try:
        _probe_write(path)
    except OSError as exc:
        raise ConfigError(f"--storage {storage} is not writable: {exc.strerror or exc}") from None
    return path


MARKER_LIMIT = 1024
"""Bytes a marker may hold ('host:pid'); a larger file under a marker's name is not one."""


def marker_path(storage: str | Path, sweep: str) -> Path:
    """The file by which a sweep's driver shows its workers which folder it means."""
    return Path(storage) / f".slackrl-sweep-{sweep}"


def place_marker(storage: str | Path, sweep: str) -> Path:
    """Leave the sweep's marker in ``storage`` (the driver, before dispatching), naming the driver (host:pid); first
    remove the markers that drivers of this host left when they died (a SIGKILL leaves its marker behind)."""
    host = socket.gethostname()
    for old in Path(storage).glob(marker_path("", "*").name):
        with contextlib.suppress(OSError, ValueError):  # a FIFO or a link planted under that name is not read
            owner_host, _, pid = read_small(old, MARKER_LIMIT).decode().strip().rpartition(":")
            if owner_host == host and not pid_alive(int(pid)):
                old.unlink()
    path = marker_path(storage, sweep)
    write_atomic(path, f"{host}:{os.getpid()}\n".encode(), folder_named=True)
    return path


def check_worker_storage(storage: str | Path, sweep: str = "") -> None:
    """On a worker: SlackrlError (one line naming --storage) unless ``storage`` is the driver's folder (its marker is
    there, when ``sweep`` names one) and checkpoints can be written to it."""
    host = socket.gethostname()
    folder = Path(storage)
    if not folder.is_dir():
        raise SlackrlError(f"--storage {storage} is not a folder on node {host}: on a cluster it must be a folder"
                           " every node mounts")
    if sweep and not marker_path(folder, sweep).is_file():
        raise SlackrlError(f"--storage {storage} on node {host} is not the driver's folder (its marker"
                           f" {marker_path(folder, sweep).name} is missing): on a cluster it must be a folder every"
                           " node mounts")
    try:
        _probe_write(own_folder(folder / CHECKPOINTS))
    except OSError as exc:
        raise SlackrlError(f"--storage {storage} is not writable on node {host}: {exc.strerror or exc}") from None


def _probe_write(folder: Path) -> None:
    """Create and remove a new file in ``folder`` (a fresh random name, created exclusively: never through a link)."""
    fd, probe = tempfile.mkstemp(prefix=f".slackrl-probe-{socket.gethostname()}-", dir=folder)
    os.close(fd)
    os.unlink(probe)
