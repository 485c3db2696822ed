#!/usr/bin/env python3
"""The compiled update against the eager one, and the bound on what compiling can gain: the time left in matmuls.

Builds two learners of one preset on Hopper's shapes (|S| 11, |A| 3, 256-256, batch 256; half the members slack,
half SAC), one eager and one with ``compile = "on"``, feeds both the same constant batch, and times them in
alternating blocks of updates in one process (A B B A …: a drifting machine slows both alike); the ratio is the
median of the pairs' ratios. Then it profiles the compiled update and reports the share of its time in the
matmuls (``aten::bmm``, ``aten::baddbmm``, ``aten::mm``, ``aten::addmm``): compiling fuses the element-wise work
but runs the same matmul kernels, so eager time / compiled matmul time bounds the ratio that fusion alone can
reach.

    python benchmarks/compiled_update.py --preset paper --members 1
    python benchmarks/compiled_update.py --preset paper --members 6 --pairs 6
    python benchmarks/compiled_update.py --preset paper --members 6 --kernels 12       # where the compiled time goes
    python benchmarks/compiled_update.py --members 6 --inductor cpp_wrapper=true       # an inductor option tried

``--inductor KEY=VALUE`` (repeatable) sets ``torch._inductor.config.KEY`` before anything compiles, so one run
measures one option against eager; ``--kernels N`` lists the compiled update's N costliest operators and kernels
(self time per update; inductor's kernels by name).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from machine import cpu_line, load_line, machine_line, publish

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from slackrl.algo.buffer import Batch  # noqa: E402  (after the path set-up above)
from slackrl.algo.learner import Learner  # noqa: E402
from slackrl.config import build_config  # noqa: E402

OBS, ACT, BATCH = 11, 3, 256
MATMULS = ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm")


def constant_batch(members: int) -> Batch:
    rng = np.random.default_rng(0)

    def t(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32))

    return Batch(t(rng.normal(size=(members, BATCH, OBS))), t(rng.uniform(-1, 1, (members, BATCH, ACT))),
                 t(rng.normal(size=(members, BATCH))), t(rng.normal(size=(members, BATCH, OBS))),
                 t(rng.uniform(size=(members, BATCH)) < 0.01))


def learner(preset: str, members: int, compile: str) -> Learner:
    methods = ["slack" if m % 2 else "sac" for m in range(members)]
    return Learner(build_config(preset, {"compile": compile, "precision": "fp32"}), OBS, ACT, list(range(members)),
                   methods)


def block_ms(learner: Learner, batch: Batch, updates: int) -> float:
    active = np.ones(learner.members, dtype=bool)
    start = time.perf_counter()
    for _ in range(updates):
        learner.update(batch, active)
    return (time.perf_counter() - start) / updates * 1000


def profiled_update(learner: Learner, batch: Batch, updates: int) -> list:
    """The profiler's per-operator averages over ``updates`` updates of ``learner`` (every member active)."""
    from torch.profiler import ProfilerActivity, profile

    active = np.ones(learner.members, dtype=bool)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(updates):
            learner.update(batch, active)
    return list(prof.key_averages())


def matmul_ms(events: list, updates: int) -> tuple[float, float]:
    """(ms per update in matmuls, ms per update in all) from the profiler's self CPU times."""
    total = sum(e.self_cpu_time_total for e in events)
    matmul = sum(e.self_cpu_time_total for e in events if e.key in MATMULS)
    return matmul / updates / 1000, total / updates / 1000


def top_operators(events: list, updates: int, count: int) -> list[str]:
    """Markdown rows of the ``count`` operators and kernels with the most self CPU time per update."""
    top = sorted(events, key=lambda e: -e.self_cpu_time_total)[:count]
    return ["| ms per update | calls per update | operator or kernel |", "|---|---|---|",
            *(f"| {e.self_cpu_time_total / updates / 1000:.2f} | {e.count / updates:g} | `{e.key[:100]}` |"
              for e in top)]


def set_inductor_options(options: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` strings into ``torch._inductor.config`` (dotted keys reach its sub-configs; values are read as
    JSON, else kept as text); a key inductor does not have is an error."""
    import json

    import torch._inductor.config as inductor_config

    applied: dict[str, object] = {}
    for option in options:
        key, sep, raw = option.partition("=")
        if not sep:
            raise SystemExit(f"--inductor {option!r}: expected KEY=VALUE")
        *path, name = key.split(".")
        owner: object = inductor_config
        for part in path:
            owner = getattr(owner, part, None)
        if owner is None or not hasattr(owner, name):
            raise SystemExit(f"--inductor {option!r}: torch._inductor.config has no {key!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        setattr(owner, name, value)
        applied[key] = value
    return applied


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=("paper", "sb3"), default="paper")
    p.add_argument("--members", type=int, default=1)
    p.add_argument("--pairs", type=int, default=8, help="eager/compiled block pairs (default 8)")
    p.add_argument("--block", type=int, default=10, help="updates per block (default 10)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--inductor", action="append", default=[], metavar="KEY=VALUE",
                   help="set torch._inductor.config.KEY before compiling (repeatable)")
    p.add_argument("--kernels", type=int, default=0, metavar="N", help="list the compiled update's N costliest kernels")
    p.add_argument("--markdown", type=Path, default=REPO / "BENCHMARKS.md")
    p.add_argument("--no-markdown", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    options = set_inductor_options(args.inductor)
    if args.kernels:
        import torch._inductor.config as inductor_config

        inductor_config.cpp.enable_kernel_profile = True  # inductor's kernels by name in the profile
    before = load_line()
    batch = constant_batch(args.members)
    eager, compiled = learner(args.preset, args.members, "off"), learner(args.preset, args.members, "on")
    start = time.perf_counter()
    compiled.compile_now(batch)
    compile_s = time.perf_counter() - start
    for one in (eager, compiled):
        block_ms(one, batch, 3)  # first updates: allocations, caches
    times: dict[str, list[float]] = {"eager": [], "compiled": []}
    for pair in range(args.pairs):
        order = (("eager", eager), ("compiled", compiled))
        for name, one in order if pair % 2 == 0 else order[::-1]:
            times[name].append(block_ms(one, batch, args.block))
    ratio = statistics.median(e / c for e, c in zip(times["eager"], times["compiled"]))
    eager_ms, compiled_ms = statistics.median(times["eager"]), statistics.median(times["compiled"])
    events = profiled_update(compiled, batch, args.block)
    in_matmuls, profiled = matmul_ms(events, args.block)
    share = in_matmuls / profiled
    bound = eager_ms / (compiled_ms * share)
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    command = " ".join(["--preset", args.preset, "--members", str(args.members), "--pairs", str(args.pairs),
                        *(f"--inductor {o}" for o in args.inductor)])
    lines = [f"## {stamp} — the compiled update against the eager one, {args.preset} preset, M = {args.members}, "
             f"{cpu_line()}", "",
             f"`python benchmarks/compiled_update.py {command}`: Hopper's shapes, 256-256, batch 256, {args.threads} torch thread(s), {args.pairs} "
             f"alternating pairs of {args.block}-update blocks. {machine_line()}. Load average before {before}, "
             f"after {load_line()}." + (f" Inductor options: {options}." if options else ""), "",
             "| eager ms | compiled ms | eager / compiled | compiled: share in matmuls | bound (eager / compiled matmul "
             "time) | compile_now |", "|---|---|---|---|---|---|",
             f"| {eager_ms:.1f} | {compiled_ms:.1f} | {ratio:.2f}× | {share:.0%} | {bound:.2f}× | {compile_s:.0f} s |"]
    if args.kernels:
        lines += ["", f"The compiled update's {args.kernels} costliest operators and kernels (self time):", "",
                  *top_operators(events, args.block, args.kernels)]
    publish(lines, None if args.no_markdown else args.markdown)


if __name__ == "__main__":
    main()
