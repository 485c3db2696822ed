"""Where groups train: in the driver process, on a local process pool, or on a Ray cluster.

Every executor streams the trainers' records back to the driver's ``on_records`` callback as they
arrive; none of them touches the database.
"""

from __future__ import annotations

import threading
from typing import Callable, Protocol, Sequence

from slackrl.errors import ConfigError
from slackrl.records import RunRecord, Sink

OnRecords = Callable[[list[RunRecord]], None]


class Job(Protocol):
    """A picklable unit of work (a training group, a batch of policy tests) that emits records."""

    run_ids: list[int]

    def run(self, sink: Sink, device: str = "cpu", stop: threading.Event | None = None) -> None: ...


class Executor(Protocol):
    """Runs jobs to completion, forwarding records; raises KeyboardInterrupt after a clean stop."""

    def run(self, jobs: Sequence[Job], on_records: OnRecords) -> None: ...


BACKENDS = ("local", "ray")


def connect_backend(backend: str, address: str | None = None, device: str = "cpu") -> None:
    """Check the backend and reach its cluster before anything is written: an unknown backend, ``--address``
    without Ray, a Ray cluster that does not answer, wants a token it was not given or has no node for a job on
    ``device`` are one-line errors."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend {backend!r}: expected 'local' or 'ray'")
    if backend == "local" and address:
        raise ConfigError(f"--address {address}: only --backend ray connects to a cluster")
    if backend == "ray":
        from slackrl.sweep.executors.ray_cluster import connect_ray

        connect_ray(address, device)


def make_executor(backend: str, workers: int, device: str, threads: int, address: str | None = None) -> Executor:
    """The executor named by ``--backend``."""
    if backend == "local":
        if workers <= 1:
            from slackrl.sweep.executors.inline import InlineExecutor

            return InlineExecutor(device, threads)
        from slackrl.sweep.executors.local import LocalPoolExecutor

        return LocalPoolExecutor(workers, device, threads)
    if backend == "ray":
        from slackrl.sweep.executors.ray_cluster import RayExecutor

        return RayExecutor(address, device, threads)
    raise ConfigError(f"--backend {backend!r}: expected 'local' or 'ray'")
