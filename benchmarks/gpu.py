#!/usr/bin/env python3
"""The GPU check (``make bench-gpu``, under 8 minutes on one GPU): the CUDA path end to end, then the update timed.

1. End to end on the device: ``slackrl train`` of a 2-member Hopper group (SAC and slack, 3000 env steps),
   ``slackrl eval`` of both runs and ``slackrl report``, each a subprocess that must exit 0.
2. One member-batched update of a ``--members`` group (paper preset, 256-256, batch 256, Hopper's shapes) timed
   eager, compiled (inductor's kernels) and compiled with CUDA graphs (``mode="reduce-overhead"``): ms per update
   and kernel launches per update, counted by torch.profiler (the CUDA runtime's launch calls; a replayed CUDA
   graph counts once). On a CPU (``--device cpu``, what the tests run, with CUDA graphs left out) the profiler
   counts aten operator calls instead.

The report (device, CPU, torch, every figure) is printed and appended to BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VARIANTS = ("eager", "compiled", "cudagraphs")
LAUNCH_CALLS = ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC", "cuLaunchKernelEx", "cudaGraphLaunch")
"""The CUDA runtime and driver calls that start work on the GPU: one per kernel, one per replayed CUDA graph."""


def slackrl(*args: str, workdir: Path) -> float:
    """Run ``slackrl ARGS`` (this interpreter's package) in ``workdir``; seconds it took; exit status 0 or raise."""
    started = time.time()
    command = [sys.executable, "-m", "slackrl.cli", *args]
    done = subprocess.run(command, cwd=workdir, capture_output=True, text=True)
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).splitlines()[-20:])
        raise RuntimeError(f"{shlex.join(command[2:])} exited with {done.returncode}:\n{tail}")
    return time.time() - started


def end_to_end(args: argparse.Namespace, workdir: Path) -> list[str]:
    """Train, evaluate and report a 2-member group on the device; one line per step with its time."""
    db = str(workdir / "gpu.db")
    lines = []
    train = ["train", "--experiment", "gpu-check", "--task", args.task, "--method", "sac", "--method", "slack",
             "--steps", str(args.steps), "--device", args.device, "--db", db, "--group-size", "2", "--quiet",
             "--set", f"learning_starts={min(1000, args.steps // 3)}"]
    lines.append(f"train: 2-member {args.task} group, {args.steps} env steps on {args.device}: "
                 f"{slackrl(*train, workdir=workdir):.0f} s")
    evaluate = ["eval", "--experiment", "gpu-check", "--db", db, "--test-episodes", str(args.test_episodes)]
    lines.append(f"eval: {args.test_episodes} test episodes per run: {slackrl(*evaluate, workdir=workdir):.0f} s")
    report = ["report", "--experiment", "gpu-check", "--db", db, "--out", str(workdir / "report")]
    lines.append(f"report: {slackrl(*report, workdir=workdir):.0f} s, "
                 f"{len(list((workdir / 'report').glob('*.png')))} figures")
    return lines


def learner_and_batch(args: argparse.Namespace, compile: str):
    """A ``--members`` group's learner (paper preset, Hopper's shapes) and one random batch, on the device."""
    import torch

    from slackrl.algo.buffer import Batch
    from slackrl.algo.learner import Learner
    from slackrl.config import build_config

    obs_dim, act_dim, batch = 11, 3, 256
    config = build_config(args.preset, {"precision": "fp32", "compile": compile})
    learner = Learner(config, obs_dim, act_dim, list(range(args.members)),
                      ["slack" if m % 2 else "sac" for m in range(args.members)], args.device)
    g = torch.Generator().manual_seed(0)
    M = args.members

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g).to(args.device)

    data = Batch(rand(M, batch, obs_dim), rand(M, batch, act_dim).clamp(-0.99, 0.99), rand(M, batch),
                 rand(M, batch, obs_dim), torch.zeros(M, batch, device=args.device))
    return learner, data


def launches(profile, device: str) -> int:
    """GPU work started (CUDA) or aten operators called (CPU) in a profile."""
    events = profile.events()
    if device.startswith("cuda"):
        return sum(1 for e in events if e.name in LAUNCH_CALLS)
    return sum(1 for e in events if e.name.startswith("aten::"))


def time_variant(args: argparse.Namespace, variant: str) -> dict:
    """ms per update (median of blocks) and launches per update of one variant; its compile time."""
    import numpy as np
    import torch
    import torch.profiler

    from slackrl.algo import compiled

    if variant != "eager":  # the learner forgets the previous variant's graphs (compiled.compile_functions)
        graphs = variant == "cudagraphs"
        compiled.compile_mode = lambda device: "reduce-overhead" if graphs else "default"
    learner, batch = learner_and_batch(args, "off" if variant == "eager" else "on")
    active = np.ones(args.members, dtype=bool)

    def sync() -> None:
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    started = time.time()
    learner.compile_now(batch)
    for _ in range(3):  # the first calls: cuBLAS handles, CUDA graph recording
        learner.update(batch, active)
    sync()
    warm = time.time() - started
    blocks = []
    for _ in range(5):
        sync()
        t0 = time.perf_counter()
        for _ in range(args.updates):
            learner.update(batch, active)
        sync()
        blocks.append((time.perf_counter() - t0) / args.updates * 1e3)
    activities = [torch.profiler.ProfilerActivity.CPU]
    with torch.profiler.profile(activities=activities) as profile:
        for _ in range(args.profiled):
            learner.update(batch, active)
        sync()
    return {"variant": variant, "ms": statistics.median(blocks), "blocks": blocks, "warm_s": warm,
            "launches": launches(profile, args.device) / args.profiled}


def report(args: argparse.Namespace, e2e: list[str], timings: list[dict], command: str) -> str:
    import torch

    sys.path.insert(0, str(REPO / "benchmarks"))
    from machine import cpu_line, machine_line

    device = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU ({cpu_line()})"
    unit = "kernel launches" if args.device.startswith("cuda") else "aten calls"
    eager = next((t["ms"] for t in timings if t["variant"] == "eager"), None)
    lines = [f"## {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC — GPU check, {device}, torch {torch.__version__}",
             "", f"- Device: {device}; CPU: {cpu_line()}; torch {torch.__version__}", f"- Machine: {machine_line()}",
             f"- Command: `{command}`", "", "End to end:", "", *[f"- {line}" for line in e2e], "",
             f"One update of a {args.members}-member group ({args.preset} preset, 256-256, batch 256, Hopper's shapes):",
             "", f"| variant | ms per update | {unit} per update | × eager | first calls (compile) |",
             "|---|---|---|---|---|"]
    for t in timings:
        speed = f"{eager / t['ms']:.2f}×" if eager else "—"
        lines.append(f"| {t['variant']} | {t['ms']:.2f} (blocks {', '.join(f'{b:.2f}' for b in t['blocks'])}) | "
                     f"{t['launches']:.0f} | {speed} | {t['warm_s']:.0f} s |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"--device {args.device}: no CUDA device is available (torch {torch.__version__}); on a CPU, "
              "--device cpu runs everything but the CUDA graphs", file=sys.stderr)
        return 2
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if bad := [v for v in variants if v not in VARIANTS]:
        print(f"--variants {','.join(bad)}: expected some of {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    if "cudagraphs" in variants and not args.device.startswith("cuda"):
        print("--variants cudagraphs needs --device cuda", file=sys.stderr)
        return 2
    command = shlex.join([os.path.relpath(sys.executable, REPO) if sys.executable.startswith(str(REPO))
                          else sys.executable, os.path.relpath(__file__, REPO), *(sys.argv[1:] if argv is None else argv)])
    with tempfile.TemporaryDirectory(prefix="slackrl-gpu-") as tmp:
        os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(Path(tmp) / "compile-cache"))
        e2e = [] if args.skip_end_to_end else end_to_end(args, Path(tmp))
        for line in e2e:
            print(line, flush=True)
        timings = []
        for variant in variants:
            timings.append(time_variant(args, variant))
            print(f"{variant}: {timings[-1]['ms']:.2f} ms per update, {timings[-1]['launches']:.0f} per update",
                  flush=True)
    text = report(args, e2e, timings, command)
    print("\n" + text)
    if not args.no_markdown:
        with open(args.markdown, "a") as f:
            f.write("\n" + text)
        print(f"appended to {args.markdown}")
    return 0


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="The CUDA path end to end, and the group update eager, compiled and "
                                "with CUDA graphs.")
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu (everything but the CUDA graphs)")
    p.add_argument("--task", default="Hopper-v4", help="the end-to-end task (default Hopper-v4)")
    p.add_argument("--steps", type=int, default=3000, help="env steps of the end-to-end runs (default 3000)")
    p.add_argument("--test-episodes", type=int, default=5, help="test episodes per run in the end-to-end eval")
    p.add_argument("--members", type=int, default=24, help="members of the timed group update (default 24)")
    p.add_argument("--preset", default="paper", choices=("paper", "sb3"), help="preset of the timed update")
    p.add_argument("--updates", type=int, default=50, help="updates per timed block (5 blocks; default 50)")
    p.add_argument("--profiled", type=int, default=5, help="updates under the profiler (default 5)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    p.add_argument("--skip-end-to-end", action="store_true", help="only time the update")
    p.add_argument("--markdown", type=Path, default=REPO / "BENCHMARKS.md", help="append the report here")
    p.add_argument("--no-markdown", action="store_true", help="print only")
    args = p.parse_args(argv)
    for name in ("steps", "members", "updates", "profiled", "test_episodes"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be a positive integer")
    return args


if __name__ == "__main__":
    sys.exit(main())
