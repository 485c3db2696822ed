"""How fast the command line answers a usage error: the wall time of one ``slackrl`` command from the shell to its
exit, median of ``--repeats`` runs, with the exit status and the first line it printed.

The targets: a usage error that needs no task lookup answers in under 0.5 s, an unknown task in under 2 s (the
CLI checks its arguments before it imports torch, gymnasium or a simulator). Run it on a quiet machine; the
load average before and after is printed. Appends a table to BENCHMARKS.md unless --no-markdown.
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import subprocess
import sys
import time
from pathlib import Path

from machine import cpu_line, load_line, publish

REPO = Path(__file__).resolve().parents[1]
SLACKRL = [sys.executable, "-m", "slackrl.cli"]
CASES: tuple[tuple[str, list[str], float], ...] = (  # what, arguments, target (s)
    ("`slackrl --help`", ["--help"], 0.5),
    ("`slackrl train -e demo --set lr=abc`", ["train", "-e", "demo", "--set", "lr=abc"], 0.5),
    ("`slackrl eval --perturb-squash tanx`", ["eval", "--perturb-squash", "tanx"], 0.5),
    ("`slackrl train --task NoSuchTask-v0 --steps 10` (gymnasium looks the task up)",
     ["train", "--task", "NoSuchTask-v0", "--steps", "10"], 2.0),
    ("`slackrl train --task Pendulum-v1 --steps 10 --set lr=abc`",
     ["train", "--task", "Pendulum-v1", "--steps", "10", "--set", "lr=abc"], 2.0),
)


def time_command(args: list[str], repeats: int) -> tuple[float, int, str]:
    """Median wall seconds over ``repeats`` runs, the last exit status and the first line of its output."""
    times, rc, first = [], 0, ""
    for _ in range(repeats):
        start = time.perf_counter()
        done = subprocess.run([*SLACKRL, *args], cwd=REPO, capture_output=True, text=True)
        times.append(time.perf_counter() - start)
        rc = done.returncode
        first = next((ln.strip() for ln in (done.stderr + done.stdout).splitlines() if ln.strip()), "")
    return statistics.median(times), rc, first


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5, help="runs per command (default %(default)s)")
    p.add_argument("--markdown", type=Path, default=REPO / "BENCHMARKS.md", help="append the table here")
    p.add_argument("--no-markdown", action="store_true", help="print only")
    args = p.parse_args()
    before = load_line()
    rows = []
    for label, argv, target in CASES:
        seconds, rc, first = time_command(argv, args.repeats)
        rows.append((label, seconds, target, rc, first))
        print(f"{seconds:6.2f} s (target {target:g} s, exit {rc}) {label}: {first[:90]}")
    after = load_line()
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"## {stamp} — how fast the command line answers a usage error, {cpu_line()}", "",
             f"`python benchmarks/usage_errors.py --repeats {args.repeats}`: wall time of one command from the shell "
             f"to its exit, median of {args.repeats} runs. Load average before {before}, after {after}.", "",
             "| command | median | target | met | exit | first line |", "|---|---|---|---|---|---|"]
    for label, seconds, target, rc, first in rows:
        lines.append(f"| {label} | {seconds:.2f} s | < {target:g} s | {'yes' if seconds < target else 'no'} | {rc} | "
                     f"{first[:80].replace('|', '/')} |")
    publish(lines, None if args.no_markdown else args.markdown)


if __name__ == "__main__":
    main()
