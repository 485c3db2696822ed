"""Ray backend: each job is a Ray task with its own CPU/GPU request; records return over a Ray queue.

The queue lives on the driver's node, so that losing any other node loses no record already sent: a task that
Ray restarts elsewhere after its node died resumes from the newest checkpoint its first attempt wrote to
``--storage``, whose records (and every record before them) are already with the driver.
"""

from __future__ import annotations

import dataclasses
import re
import socket
from typing import Sequence

from slackrl.errors import SlackrlError
from slackrl.records import RunFailed, RunRecord, RunStarted, from_wire, to_wire
from slackrl.sweep.executors import Job, OnRecords

RAY_HINT = "the ray backend needs Ray: pip install 'slackrl[ray]'"
TOKEN_HINT = ("copy the head's token (`ray get-auth-token` there) to ~/.ray/auth_token on this machine, or set"
              " RAY_AUTH_TOKEN_PATH to a file holding it")
PROBE_TIMEOUT = 5.0
"""Seconds to wait for a TCP answer from ``--address`` before calling the cluster unreachable."""
_HOST_PORT = re.compile(r"^\[?(?P<host>[^\[\]/]+?)\]?:(?P<port>\d+)$")


class _RayQueueSink:
    """A task's sink: puts records on the driver's queue in their wire form, naming the node in RunStarted."""

    def __init__(self, q, node: str) -> None:
        self.q, self.node = q, node

    def emit(self, record: RunRecord) -> None:
        if isinstance(record, RunStarted):
            record = dataclasses.replace(record, node=self.node)
        self.q.put(to_wire(record))


def _run_on_ray(job: Job, q, device: str, threads: int) -> None:
    import ray
    import torch

    from slackrl.train.runtime import subnormals_flushed

    with subnormals_flushed():  # a Ray worker process may run other code afterwards
        if threads:
            torch.set_num_threads(threads)
        job.run(_RayQueueSink(q, ray.get_runtime_context().get_node_id()), device)


def probe_address(address: str, timeout: float = PROBE_TIMEOUT) -> None:
    """SlackrlError unless something accepts a TCP connection at ``host:port`` (other forms are left to Ray)."""
    found = _HOST_PORT.match(address)
    if not found:
        return
    try:
        socket.create_connection((found["host"], int(found["port"])), timeout=timeout).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise SlackrlError(f"--address {address}: no Ray cluster answers there ({reason})") from None


def connect_ray(address: str | None, device: str = "cpu") -> None:
    """Join the cluster at ``address`` ('auto' or host:port), or start a Ray of this process's own when it is None,
    never attaching to whatever cluster an earlier ``ray start`` on this machine left recorded. One-line
    SlackrlError for a cluster that does not answer, wants a token this process lacks, or has no node for a job on
    ``device`` (one CPU, and one GPU for cuda)."""
    try:
        import ray
    except ImportError:
        raise SlackrlError(RAY_HINT) from None
    if not ray.is_initialized():
        _init(address)
    check_feasible(ray.nodes(), 1, 1 if device.startswith("cuda") else 0, address)


def _init(address: str | None) -> None:
    import ray
    from ray.exceptions import AuthenticationError

    where = f"Ray at {address}" if address else "a new local Ray"
    try:
        if address is None:
            ray.init(address="local", include_dashboard=False, log_to_driver=False)
        else:
            probe_address(address)
            ray.init(address=address, log_to_driver=False)
    except AuthenticationError:
        ray.shutdown()
        raise SlackrlError(f"{where} wants its authentication token, and this process has none that it accepts: "
                           f"{TOKEN_HINT}") from None
    except (ConnectionError, RuntimeError, ValueError) as exc:
        ray.shutdown()
        raise SlackrlError(f"cannot connect to {where}: {' '.join(str(exc).split())}") from None


def check_feasible(nodes: list[dict], num_cpus: float, num_gpus: float, address: str | None) -> None:
    """SlackrlError unless some node alive in ``nodes`` (``ray.nodes()``) offers a job's CPUs and GPUs: Ray would
    otherwise hold the job back, waiting for a node that never comes."""
    offers = [n.get("Resources", {}) for n in nodes if n.get("Alive")]
    if any(r.get("CPU", 0) >= num_cpus and r.get("GPU", 0) >= num_gpus for r in offers):
        return
    wanted = f"{num_cpus:g} CPU" + (f" and {num_gpus:g} GPU" if num_gpus else "")
    largest = ", ".join(sorted({f"{r.get('CPU', 0):g} CPU/{r.get('GPU', 0):g} GPU" for r in offers})) or "none"
    raise SlackrlError(f"no node of {f'the Ray cluster at {address}' if address else 'the local Ray'} offers {wanted}"
                       f" for one job (its nodes: {largest}); start nodes with more (ray start --num-cpus/--num-gpus)")


def _queue_on_this_node():
    """A Ray queue pinned to the driver's node (where losing another node cannot take it along)."""
    import ray
    from ray.util.queue import Queue
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
    return Queue(actor_options={"num_cpus": 0, "scheduling_strategy": here})


class RayExecutor:
    """One Ray task per job on the cluster at ``address`` ('auto', host:port, or None for a Ray of its own).

    ``max_retries``: how often Ray restarts a task whose worker or node died (each restart resumes its members
    from their newest checkpoint)."""

    def __init__(self, address: str | None, device: str = "cpu", threads: int = 1, max_retries: int = 2) -> None:
        self.address, self.device, self.threads, self.max_retries = address, device, threads, max_retries

    def run(self, jobs: Sequence[Job], on_records: OnRecords) -> None:
        import ray
        from ray.util.queue import Empty

        connect_ray(self.address, self.device)
        num_cpus, num_gpus = max(self.threads, 1), 1 if self.device.startswith("cuda") else 0
        check_feasible(ray.nodes(), num_cpus, num_gpus, self.address)
        q = _queue_on_this_node()
        task = ray.remote(_run_on_ray).options(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=self.max_retries)
        refs = {task.remote(j, q, self.device, self.threads): j for j in jobs}

        def drain(timeout: float) -> int:
            try:
                batch = [q.get(timeout=timeout)]
                batch += q.get_nowait_batch(q.qsize()) if q.qsize() else []
            except Empty:
                return 0
            on_records([from_wire(w) for w in batch])
            return len(batch)

        pending = list(refs)
        try:
            while pending:
                drain(0.2)
                done, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
                for ref in done:
                    try:
                        ray.get(ref)
                    except Exception as exc:  # a task that failed after its retries
                        reason = " ".join(str(exc).split())[:500]
                        on_records([RunFailed(r, error=f"ray task failed: {reason}", job_crash=True)
                                    for r in refs[ref].run_ids])
            while drain(0.1):
                pass
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            while drain(0.1):
                pass
            raise
        finally:
            q.shutdown()
