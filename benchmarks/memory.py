"""Peak resident memory of a benchmark process and of the worker processes it started and reaped.

getrusage's ru_maxrss is the peak RSS of this process (RUSAGE_SELF) or of the largest child it has
waited for (RUSAGE_CHILDREN): a child counts only once reaped, so :func:`reap_children` first.
"""

from __future__ import annotations

import multiprocessing
import resource
import sys
import time
from pathlib import Path

MB = 1024 * 1024


def _bytes(ru_maxrss: int) -> int:
    """ru_maxrss is in kilobytes on Linux and in bytes on macOS."""
    return int(ru_maxrss) if sys.platform == "darwin" else int(ru_maxrss) * 1024


def peak_rss() -> int:
    """Peak RSS of this process, in bytes."""
    return _bytes(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def children_peak_rss() -> int:
    """Peak RSS of the largest reaped child of this process (and of their reaped children), in bytes."""
    return _bytes(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)


def reap_children(timeout: float) -> bool:
    """Wait until multiprocessing's children (a finished pool's workers) have exited and been reaped."""
    deadline = time.monotonic() + timeout
    while multiprocessing.active_children():  # joins, and so reaps, the ones that have exited
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def status_mb(field: str, pid: int | str = "self") -> float | None:
    """A memory field of a process's /proc status (VmRSS, VmHWM, ...) in MB; None once the process is gone or
    where /proc has no such field."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def fmt_mb(n: float | None) -> str:
    """Bytes for people: '372 MB', '2.8 MB', '475 kB'."""
    if n is None:
        return "—"
    if abs(n) >= 10 * MB:
        return f"{n / MB:,.0f} MB"
    return f"{n / MB:.1f} MB" if abs(n) >= MB else f"{n / 1024:,.0f} kB"
