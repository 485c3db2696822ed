"""Process-level settings for training: the allocator, subnormal floats, the thread count and the compile cache.

Pool workers apply the first three as they start (:func:`prepare_worker_process`); training in someone else's
process flushes subnormals only for the duration of the run (:func:`subnormals_flushed`). The thread count comes
from the CPUs this process may use (:func:`usable_cpus`), not from the machine's core count.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import os
import sys
from pathlib import Path
from typing import Iterator, NamedTuple

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)
_tuned = False
_cache_set_here: str | None = None


def keep_freed_memory() -> bool:
    """Stop glibc from handing every freed activation back to the kernel.

    A training update allocates and frees the same few hundred kB tensors thousands of times a second.
    By default glibc serves blocks of that size with mmap and returns freed heap tops to the kernel, so
    every update page-faults afresh (BENCHMARKS.md has the counts). Raising both thresholds keeps those pages in
    the process; peak RSS does not grow, since the same peak working set is live either way. Returns whether it
    applied (glibc only).
    """
    global _tuned
    if _tuned:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024) == 1 and mallopt(_M_TRIM_THRESHOLD, 1024**3) == 1
    _tuned = ok
    return ok


def flush_subnormals() -> bool:
    """Treat subnormal floats (|x| < 1.2e-38) as zero in this thread and in every thread it starts from now on.

    Adam's moments of a weight whose gradient has gone to zero (a dead ReLU unit) decay geometrically
    through the subnormal range, where x86 arithmetic is ~10-100x slower; the second moment (β₂ = 0.999)
    stays there for ~16,000 steps (BENCHMARKS.md has the measured effect). Values that small change no result.

    Threads copy the floating-point mode of the thread that starts them, so this must run before torch
    starts its thread pool (before ``torch.set_num_threads`` or the first parallel op). Process-wide and
    permanent: for worker processes; in-process training uses :func:`subnormals_flushed`. Returns whether
    the CPU supports it (x86 with SSE3).
    """
    import torch

    return bool(torch.set_flush_denormal(True))


def flushes_subnormals() -> bool:
    """Whether this thread currently flushes subnormal results to zero."""
    import torch

    return (torch.tensor([1e-30]) * 1e-9).item() == 0.0


@contextlib.contextmanager
def subnormals_flushed() -> Iterator[None]:
    """:func:`flush_subnormals` for the duration of a block, then this thread's previous mode again, so that
    training in someone else's process (a notebook, pytest) leaves its floating-point mode as it was.
    torch threads started inside the block (the first parallel op starts them) keep flushing."""
    was = flushes_subnormals()
    flush_subnormals()
    try:
        yield
    finally:
        if not was:
            import torch

            torch.set_flush_denormal(False)


def prepare_worker_process(threads: int = 0) -> None:
    """For a process that only trains: flush subnormals, keep freed memory, then set torch's intra-op thread
    count (0 leaves it alone), in that order."""
    flush_subnormals()
    keep_freed_memory()
    if threads:
        import torch

        torch.set_num_threads(threads)


class CpuAllowance(NamedTuple):
    """How many CPUs this process may keep busy, and what set that number."""

    cpus: int
    limited_by: str
    """'affinity mask', 'cgroup CPU quota', 'Slurm allocation' or 'core count'."""


def cgroup_cpu_quota(root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """CPUs' worth of time the cgroup quota allows (cgroup v2 ``cpu.max``, v1 ``cpu.cfs_quota_us``), None when
    unlimited or unreadable."""
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return None if quota <= 0 or period <= 0 else quota / period
    except (OSError, ValueError):
        return None


def slurm_cpus(environ: dict | None = None) -> int | None:
    """The CPUs Slurm gave this task (``SLURM_CPUS_PER_TASK``), None outside Slurm or when unset."""
    value = (os.environ if environ is None else environ).get("SLURM_CPUS_PER_TASK", "")
    return int(value) if value.isdigit() and int(value) > 0 else None


def usable_cpus(cgroup_root: Path = Path("/sys/fs/cgroup"), environ: dict | None = None) -> CpuAllowance:
    """The fewest CPUs that any of the affinity mask, the cgroup's CPU quota (rounded down, at least 1) and Slurm's
    allocation leave this process; the core count when none limits it."""
    found = [CpuAllowance(max(os.cpu_count() or 1, 1), "core count")]
    if hasattr(os, "sched_getaffinity"):
        found.append(CpuAllowance(len(os.sched_getaffinity(0)), "affinity mask"))
    quota = cgroup_cpu_quota(cgroup_root)
    if quota is not None:
        found.append(CpuAllowance(max(math.floor(quota), 1), "cgroup CPU quota"))
    slurm = slurm_cpus(environ)
    if slurm is not None:
        found.append(CpuAllowance(slurm, "Slurm allocation"))
    return min(found, key=lambda a: a.cpus)


def inductor_default_cache() -> str | None:
    """The folder inductor falls back to without TORCHINDUCTOR_CACHE_DIR (``/tmp/torchinductor_<user>``), which its
    first use, importing torch._dynamo included, writes into that variable; None where this torch has no such
    function."""
    try:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    except ImportError:
        return None
    return os.path.abspath(default_cache_dir())


def use_compile_cache(storage: str | Path) -> Path:
    """Keep torch.compile's artefacts (inductor's kernels and graphs) in ``<storage>/compile-cache``, so that another
    worker of the sweep, or the run resumed, loads them instead of compiling again; a TORCHINDUCTOR_CACHE_DIR set
    by the user wins, but not inductor's own default, which inductor puts there itself once anything has imported
    it. Returns the folder in use."""
    global _cache_set_here
    chosen = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if chosen in (None, _cache_set_here) or os.path.abspath(chosen) == inductor_default_cache():
        _cache_set_here = os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(Path(storage).absolute() / "compile-cache")
    return Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])


def thread_plan(workers: int, override: int | None = None, allowance: CpuAllowance | None = None) -> tuple[int, str]:
    """torch threads per worker process and the line that says why: ``override`` (``--threads``) when given, else
    the usable CPUs (:func:`usable_cpus`) shared among ``workers``, at least one each."""
    if override is not None:
        return override, f"{workers} worker(s) × {override} torch thread(s) (--threads {override})"
    allowance = allowance or usable_cpus()
    threads = max(allowance.cpus // max(workers, 1), 1)
    return threads, (f"{workers} worker(s) × {threads} torch thread(s): {allowance.cpus} usable CPU(s), set by the"
                     f" {allowance.limited_by}")


def prefer_passive_waits() -> bool:
    """Let torch's OpenMP threads sleep rather than spin while they wait for work (OMP_WAIT_POLICY=PASSIVE), unless
    the user chose a policy. A spinning thread takes a core that another process needs: on a loaded 2-core machine a
    2-thread CartPole update measured 148-400 ms spinning and 53 ms passive (BENCHMARKS.md). OpenMP reads the
    variable once, when torch loads: this must run before torch is imported, and then holds for every process
    started from this one. Returns whether passive waits are in effect."""
    if "OMP_WAIT_POLICY" not in os.environ and "torch" not in sys.modules:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"
