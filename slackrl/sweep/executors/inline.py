"""Run jobs one after another inside the driver process (one worker; also what tests use)."""

from __future__ import annotations

import threading
from typing import Sequence

import torch

from slackrl.records import CallbackSink
from slackrl.sweep.executors import Job, OnRecords
from slackrl.train.runtime import subnormals_flushed


class InlineExecutor:
    """No subprocesses: jobs run one after another and records go straight to the writer callback."""

    def __init__(self, device: str = "cpu", threads: int = 0) -> None:
        self.device, self.threads = device, threads

    def run(self, jobs: Sequence[Job], on_records: OnRecords) -> None:
        sink = CallbackSink(lambda record: on_records([record]))
        stop = threading.Event()
        with subnormals_flushed():  # before torch's threads start, so that they flush too
            if self.threads:
                torch.set_num_threads(self.threads)
            for job in jobs:
                job.run(sink, self.device, stop)
