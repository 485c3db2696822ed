"""Does a training worker's memory stay flat? Resident memory of a paper-preset `slackrl train` over a long run.

Trains one group (by default the PyBullet HopperBulletEnv-v0, sac and slack, seed 0: two members) with a budget it
cannot finish in ``--minutes``, samples the RSS (``/proc/<pid>/status``'s VmRSS) of the process that trains it every
``--every`` seconds, then stops it with SIGTERM as a scheduler would. One group is trained in the driver process
itself (the scheduler starts no pool for a single group), so that process is the worker measured; with a pool it
is the largest of the run's processes. The replay
buffer is sized (``--buffer``) to be full before the warm-up ends, so a filling buffer is not read as growth.

The target: after the warm-up the training process's RSS stays within 5 % of its value at the warm-up's end. The
warm-up ends at the first sample after both ``--warmup`` minutes and a full replay buffer (the env steps come from
the run's database): before that, memory grows by design (the buffer's pages, the first updates' optimiser state). Prints the samples and the verdict, and appends them to BENCHMARKS.md unless --no-markdown.

    python benchmarks/soak.py --precision fp32 --minutes 30
    python benchmarks/soak.py --precision bf16 --minutes 30
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu_line, load_line, publish
from memory import status_mb

REPO = Path(__file__).resolve().parents[1]
TOLERANCE = 0.05


def session_pids(sid: int) -> list[int]:
    """The processes of session ``sid`` (the driver started it with a session of its own)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(fields[3]) == sid:  # state, ppid, pgrp, session
                pids.append(int(entry.name))
    return sorted(pids)


def env_steps(db: Path) -> int:
    """The most env steps any member has recorded (0 before its first episode)."""
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as conn:
            return int(conn.execute("SELECT COALESCE(MAX(env_step), 0) FROM episodes").fetchone()[0])
    except sqlite3.Error:
        return 0


def soak(args: argparse.Namespace, folder: Path) -> list[tuple[float, int, float, float]]:
    """(minutes, env steps, MB of every process of the run together, MB of the one that trains) per sample."""
    command = [sys.executable, "-m", "slackrl.cli", "train", "--task", args.task, "--method", "sac", "--method", "slack",
               "--seed", "0", "--steps", "10000000", "--preset", "paper", "--set", f"precision={args.precision}",
               "--set", f"buffer_size={args.buffer}", "--set", "checkpoint_every=0", "--group-size", "2",
               "--threads", str(args.threads), "--db", str(folder / "soak.db"), "--experiment", "soak", "--quiet"]
    log = (folder / "train.log").open("w")
    proc = subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    samples = []
    start = time.monotonic()
    try:
        while (elapsed := time.monotonic() - start) < args.minutes * 60:
            if proc.poll() is not None:
                raise SystemExit(f"slackrl train exited early (rc {proc.returncode}): see {folder / 'train.log'}")
            sizes = [status_mb("VmRSS", p) or 0.0 for p in session_pids(proc.pid)]
            samples.append((elapsed / 60, env_steps(folder / "soak.db"), sum(sizes), max(sizes, default=0.0)))
            print(f"{elapsed / 60:6.1f} min  {samples[-1][1]:7d} steps  all {samples[-1][2]:7.1f} MB  training process"
                  f" {samples[-1][3]:7.1f} MB", flush=True)
            time.sleep(args.every)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        log.close()
    return samples


def verdict(samples: list[tuple[float, int, float, float]], warmup: float,
            buffer: int) -> tuple[float, float, float, float, bool]:
    """When the warm-up ended (minutes), the training process's MB then, its largest after, the growth and whether
    it is within 5 %."""
    after = [s for s in samples if s[0] >= warmup and s[1] >= buffer]
    if len(after) < 2:
        raise SystemExit(f"the buffer ({buffer} steps) was not full before the end: run longer, or pass a smaller --buffer")
    base, peak = after[0][3], max(s[3] for s in after)
    growth = (peak - base) / base if base else float("nan")
    return after[0][0], base, peak, growth, growth <= TOLERANCE


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="HopperBulletEnv-v0")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--warmup", type=float, default=5.0, help="minutes before the RSS is held to its target")
    p.add_argument("--every", type=float, default=30.0, help="seconds between samples")
    p.add_argument("--buffer", type=int, default=20_000, help="replay capacity per member (full before the warm-up ends)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--markdown", type=Path, default=REPO / "BENCHMARKS.md")
    p.add_argument("--no-markdown", action="store_true")
    args = p.parse_args()
    before = load_line()
    with tempfile.TemporaryDirectory(prefix="slackrl-soak-") as tmp:
        samples = soak(args, Path(tmp))
    start, base, peak, growth, ok = verdict(samples, args.warmup, args.buffer)
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    every = max(1, len(samples) // 12)
    lines = [f"## {stamp} — worker memory over {args.minutes:g} minutes, paper preset, {args.precision}, {cpu_line()}",
             "",
             f"`python benchmarks/soak.py --precision {args.precision} --minutes {args.minutes:g}`: {args.task}, sac and "
             f"slack (one group of 2 members, trained in the driver process), buffer {args.buffer} per member, {args.threads} torch thread(s). Load "
             f"average before {before}, after {load_line()}.", "",
             f"RSS of the training process once the warm-up ended (minute {start:.1f}: at least {args.warmup:g} minutes "
             f"and a full buffer): {base:.1f} MB; at most {peak:.1f} MB after it ({growth:+.1%}; target ≤ "
             f"+{TOLERANCE:.0%}): **{'pass' if ok else 'FAIL'}**.", "",
             "| minute | env steps | all processes, MB | training process, MB |", "|---|---|---|---|"]
    lines += [f"| {m:.1f} | {n} | {d:.1f} | {w:.1f} |" for m, n, d, w in samples[::every]]
    publish(lines, None if args.no_markdown else args.markdown)


if __name__ == "__main__":
    main()
