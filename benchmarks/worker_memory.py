#!/usr/bin/env python3
"""Where a training worker's memory goes: resident memory stage by stage for one member group, eager and compiled.

Each mode runs in a fresh process (this script re-invoked with ``--child MODE``) that sets glibc's allocator as a
pool worker does (:func:`slackrl.train.runtime.keep_freed_memory`) and reads its VmRSS after each stage: importing
torch; importing slackrl's learner; importing torch._dynamo and inductor (compiled only: what ``compile = "on"``
adds to a worker before anything compiles); building a learner of ``--members`` members (Hopper's shapes, as
``compiled_update.py`` builds them); its first two updates (the compile, cold: each compiled child has a fresh
inductor cache) and their peak; and the peak over the ``--updates`` updates after those (VmHWM, reset by
``/proc/self/clear_refs`` before each). `throughput.py` judges a worker's peak RSS above its replay buffers
against 400 MB eager and 550 MB compiled; this says which part of that is torch, which the compiler and which the
update itself.
Linux only (``/proc``). Appends to BENCHMARKS.md unless --no-markdown.

    python benchmarks/worker_memory.py --preset paper --members 6
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from machine import cpu_line, load_line, machine_line, publish
from memory import status_mb

REPO = Path(__file__).resolve().parents[1]
MODES = ("eager", "compiled")


def rss(field: str = "VmRSS") -> float:
    """This process's VmRSS (or another /proc status field) in MB."""
    mb = status_mb(field)
    if mb is None:
        raise SystemExit(f"/proc/self/status has no {field}")
    return mb


def stages(mode: str, preset: str, members: int, updates: int) -> list[tuple[str, float]]:
    """The stages of one worker's life and its RSS (MB) after each; the last is the peak over ``updates``."""
    sys.path.insert(0, str(REPO))
    from slackrl.train.runtime import keep_freed_memory

    keep_freed_memory()
    out = []
    import numpy as np
    import torch

    torch.set_num_threads(1)
    out.append(("torch imported", rss()))
    from compiled_update import constant_batch, learner

    out.append(("slackrl's learner imported", rss()))
    if mode == "compiled":
        import torch._dynamo  # noqa: F401  (what compile = "on" imports)
        import torch._inductor.compile_fx  # noqa: F401

        out.append(("torch._dynamo and inductor imported", rss()))
    model = learner(preset, members, "on" if mode == "compiled" else "off")
    batch, active = constant_batch(members), np.ones(members, dtype=bool)
    out.append((f"learner of {members} member(s) built", rss()))
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS, so the next peak is of the first updates
    for _ in range(2):
        model.update(batch, active)
    out.append(("after its first 2 updates (compiled: a cold compile)", rss()))
    out.append(("peak during those", rss("VmHWM")))
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
    for _ in range(updates):
        model.update(batch, active)
    out.append((f"peak over the next {updates} updates", rss("VmHWM")))
    return out


def run_mode(mode: str, args: argparse.Namespace) -> list[tuple[str, float]]:
    """:func:`stages` in a fresh process, compiled ones with an empty inductor cache."""
    with tempfile.TemporaryDirectory(prefix="slackrl-memory-") as cache:
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache)
        done = subprocess.run([sys.executable, __file__, "--child", mode, "--preset", args.preset, "--members",
                               str(args.members), "--updates", str(args.updates)], env=env, capture_output=True,
                              text=True)
    if done.returncode != 0:
        raise SystemExit(f"the {mode} worker failed: {(done.stderr.strip().splitlines() or ['no output'])[-1]}")
    return [tuple(row) for row in json.loads(done.stdout.strip().splitlines()[-1])]


def table(results: dict[str, list[tuple[str, float]]]) -> list[str]:
    """One row per stage, one column per mode (— where a mode has no such stage)."""
    ordered = sorted(results.values(), key=len, reverse=True)  # the mode with every stage gives the order
    names = list(dict.fromkeys(name for rows in ordered for name, _ in rows))
    lines = ["| stage | " + " | ".join(f"{mode}, RSS MB" for mode in results) + " |",
             "|---|" + "---|" * len(results)]
    for name in names:
        cells = [next((f"{mb:.0f}" for n, mb in rows if n == name), "—") for rows in results.values()]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper", choices=("paper", "sb3"))
    parser.add_argument("--members", type=int, default=6)
    parser.add_argument("--updates", type=int, default=200, help="updates after the first two (the steady state)")
    parser.add_argument("--modes", default=",".join(MODES), help="comma-separated: eager, compiled")
    parser.add_argument("--child", choices=MODES, help=argparse.SUPPRESS)
    parser.add_argument("--no-markdown", action="store_true", help="print only; append nothing to BENCHMARKS.md")
    args = parser.parse_args()
    if not Path("/proc/self/clear_refs").exists():
        raise SystemExit("worker_memory.py reads /proc (Linux only)")
    if args.members < 1 or args.updates < 1:
        raise SystemExit(f"--members {args.members}, --updates {args.updates}: both must be positive")
    if args.child:
        print(json.dumps(stages(args.child, args.preset, args.members, args.updates)))
        return
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = sorted(set(modes) - set(MODES))
    if unknown or not modes:
        raise SystemExit(f"--modes {args.modes!r}: expected some of {', '.join(MODES)}")
    results = {mode: run_mode(mode, args) for mode in modes}
    import datetime as dt

    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"## {stamp} — where a worker's memory goes, {args.preset} preset, M = {args.members}, {cpu_line()}", "",
             f"`python benchmarks/worker_memory.py --preset {args.preset} --members {args.members} --updates"
             f" {args.updates}`: one process per mode, glibc set as a pool worker sets it, Hopper's shapes, fp32,"
             f" 1 torch thread, a constant batch (no environment, no replay buffer). {machine_line()}."
             f" Load average {load_line()}.", "", *table(results)]
    publish(lines, None if args.no_markdown else REPO / "BENCHMARKS.md")


if __name__ == "__main__":
    main()
