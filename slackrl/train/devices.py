"""Which torch device a command trains or tests on, and how many worker processes suit it."""

from __future__ import annotations

import torch

from slackrl.errors import ConfigError, did_you_mean
from slackrl.train.runtime import usable_cpus

DEVICES = ("cpu", "cuda", "auto")


def resolve_device(device: str) -> str:
    """'auto' → 'cuda' when available, else 'cpu'; ConfigError for unknown names or a missing GPU."""
    if device not in DEVICES and not device.startswith("cuda:"):
        raise ConfigError(f"--device {device!r}: expected one of {', '.join(DEVICES)}{did_you_mean(device, DEVICES)}")
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device is available (torch {torch.__version__})")
    return device


def default_workers(device: str) -> int:
    """Worker processes: one per usable CPU (affinity mask, cgroup quota, Slurm) on CPU, one per GPU otherwise."""
    if device.startswith("cuda"):
        return max(torch.cuda.device_count(), 1)
    return usable_cpus().cpus
