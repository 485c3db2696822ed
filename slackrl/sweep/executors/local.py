"""A local process pool: one job (a group, a batch of tests) per worker at a time, records streamed back over a queue."""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Sequence

from slackrl.sweep.executors import Job, OnRecords
from slackrl.records import Record
from slackrl.train.runtime import prepare_worker_process

_QUEUE = None
_STOP = None


class QueueSink:
    """A worker's sink: puts records on the driver's queue."""

    def __init__(self, q) -> None:
        self.q = q

    def emit(self, record: Record) -> None:
        self.q.put(record)


def _exit_with_driver(driver_pid: int) -> None:
    """Exit the worker once the driver is gone: a SIGKILLed driver cannot stop its pool, and an orphaned worker
    would go on training (and checkpointing) runs that a rerun has meanwhile claimed and restarted."""
    while True:
        time.sleep(0.5)
        if os.getppid() != driver_pid:
            os._exit(1)


def _init_worker(q, stop, threads: int, driver_pid: int | None = None) -> None:
    global _QUEUE, _STOP
    _QUEUE, _STOP = q, stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides how to stop (SIGTERM to the whole job too)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if driver_pid is not None:
        threading.Thread(target=_exit_with_driver, args=(driver_pid,), daemon=True, name="exit-with-driver").start()
    prepare_worker_process(threads)
    if threads:
        import torch

        torch.set_num_interop_threads(1)


def _run_job(job: Job, device: str) -> None:
    job.run(QueueSink(_QUEUE), device, _STOP)


def drain(q, on_records: OnRecords, timeout: float = 0.2, limit: int = 1000) -> int:
    """Move queued records to ``on_records`` in one batch; returns how many."""
    batch: list[Record] = []
    try:
        batch.append(q.get(timeout=timeout))
        while len(batch) < limit:
            batch.append(q.get_nowait())
    except queue.Empty:
        pass
    if batch:
        on_records(batch)
    return len(batch)


class LocalPoolExecutor:
    """``workers`` spawned processes, each running one job at a time with ``threads`` torch threads."""

    def __init__(self, workers: int, device: str = "cpu", threads: int = 1) -> None:
        self.workers, self.device, self.threads = workers, device, threads

    def run(self, jobs: Sequence[Job], on_records: OnRecords) -> None:
        ctx = mp.get_context("spawn")
        q, stop = ctx.Queue(), ctx.Event()
        pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(q, stop, self.threads, os.getpid()))
        futures: dict[Future, Job] = {pool.submit(_run_job, j, self.device): j for j in jobs}
        try:
            pending = set(futures)
            while pending:
                drain(q, on_records)
                done, pending = wait(pending, timeout=0, return_when=FIRST_COMPLETED)
                for future in done:
                    self._report_crash(future, futures[future], on_records)
            while drain(q, on_records, timeout=0.05):
                pass
        except KeyboardInterrupt:
            stop.set()
            for future in futures:
                future.cancel()
            wait([f for f in futures if not f.cancelled()], timeout=60)
            while drain(q, on_records, timeout=0.1):
                pass
            raise
        finally:
            pool.shutdown(wait=False, cancel_futures=True)

    @staticmethod
    def _report_crash(future: Future, job: Job, on_records: OnRecords) -> None:
        exc = future.exception()
        if exc is None:
            return
        reason = "worker process died" if isinstance(exc, BrokenProcessPool) else f"{type(exc).__name__}: {exc}"
        # the writer never marks a finished run failed, so this only touches the job's unfinished runs
        on_records([Record("failed", run_id, {"error": reason, "job_crash": True}) for run_id in job.run_ids])
