"""What a benchmark result was measured on: the CPU, its bf16 instructions, the library versions, the load."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path


def cores() -> int:
    return max(os.cpu_count() or 1, 1)


@functools.cache
def cpu() -> tuple[str, tuple[str, ...]]:
    """The CPU's model name (/proc/cpuinfo, else lscpu) and its native bf16 instructions."""
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        info = subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
    model = next((ln.split(":", 1)[1].strip() for ln in info if ln.startswith(("model name", "Model name:"))),
                 platform.processor() or platform.machine())
    flags = next((ln.split(":", 1)[1].split() for ln in info if ln.startswith(("flags", "Flags:"))), [])
    return model, tuple(f for f in ("amx_bf16", "avx512_bf16") if f in flags)


def bf16_native(isa: str) -> bool:
    """Whether bf16 matmuls run on native instructions under this ISA ('native' or 'avx2', which has none)."""
    return bool(cpu()[1]) and isa == "native"


def cpu_line() -> str:
    """'Intel(R) Xeon(R) Processor (bf16: amx_bf16, avx512_bf16)'."""
    model, bf16 = cpu()
    return f"{model} ({'bf16: ' + ', '.join(bf16) if bf16 else 'no native bf16'})"


def machine_line() -> str:
    """Cores, RAM, OS, Python, torch's threads and ISA, library versions and the device."""
    import torch

    def v(pkg: str) -> str:
        try:
            return version(pkg)
        except PackageNotFoundError:
            return "not installed"

    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    cuda = f"cuda ({torch.cuda.get_device_name()})" if torch.cuda.is_available() else "cpu (no CUDA device)"
    return (f"{cores()} cores, {ram:.0f} GiB RAM, {platform.system()} {platform.release()}, Python "
            f"{platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads, ISA "
            f"{torch.backends.cpu.get_cpu_capability()} by default), SB3 {v('stable-baselines3')}, gymnasium "
            f"{v('gymnasium')}, mujoco {v('mujoco')}, slackrl {v('slackrl')}, device {cuda}")


def load_line() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def publish(lines: list[str], markdown: Path | None) -> None:
    """Print a benchmark's Markdown report and, unless ``markdown`` is None, append it to that file."""
    text = "\n".join(lines) + "\n"
    print(text)
    if markdown is not None:
        with markdown.open("a", encoding="utf-8") as fh:
            fh.write("\n" + text)
