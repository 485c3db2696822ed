"""Shared fixtures: tiny configurations that train in seconds."""

from __future__ import annotations

from slackrl.train.runtime import prefer_passive_waits

prefer_passive_waits()  # as `slackrl train` does, before torch loads: OpenMP threads sleep, not spin, while they wait

import pytest  # noqa: E402
import torch  # noqa: E402

from slackrl.config import build_config  # noqa: E402


@pytest.fixture
def tiny_config():
    """Small nets and batches: enough to exercise every code path quickly."""
    return build_config("sb3", {"hidden": [32, 32], "batch_size": 32, "learning_starts": 50, "checkpoint_every": 0})


@pytest.fixture
def one_torch_thread(monkeypatch):
    """In-process training on one torch thread. On a shared 2-core machine two OpenMP threads spin against other
    processes and run ~10× slower; both halves of every comparison run on the same single thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)  # the inline executor would ask for all cores
    yield
    monkeypatch.undo()
    torch.set_num_threads(before)
