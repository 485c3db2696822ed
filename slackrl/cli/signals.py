"""SIGTERM (``timeout``, ``kill``, Slurm's ``scancel`` and time limit) stops a command the way Ctrl-C does: the
sweep marks its unfinished runs 'interrupted' and the command exits with 143 (128 + SIGTERM), not with its runs
left 'running'."""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

TERMINATED = 128 + signal.SIGTERM


class Terminated(KeyboardInterrupt):
    """Raised in the main thread on SIGTERM; every ``except KeyboardInterrupt`` handles it as Ctrl-C."""


class SigtermWatch:
    """Whether SIGTERM arrived while :func:`sigterm_as_interrupt` was active."""

    received = False


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[SigtermWatch]:
    """While active (in the main thread), SIGTERM raises :class:`Terminated`; the previous handler comes back after."""
    watch = SigtermWatch()
    if threading.current_thread() is not threading.main_thread():
        yield watch
        return

    def handler(signum, frame) -> None:
        watch.received = True
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield watch
    finally:
        signal.signal(signal.SIGTERM, previous)
