#!/usr/bin/env python3
"""Throughput benchmark: slackrl's member-batched SAC against Stable-Baselines3 SAC.

Every case trains the same task (Hopper-v4) with SAC, 256-256 nets, batch 256 and one gradient step per env
step, in its own subprocess (this script re-invoked with ``--case NAME``) so that each process's peak RSS can
be read; ``--isa avx2`` runs the cases again with torch, oneDNN and MKL held to AVX2. Throughput is measured
over the last ``--steps`` env steps of every run. The report (rates, ratios, peak RSS against the replay
buffers' raw size, PASS/FAIL per target, the CPU, the ISA torch used, the torch version) is printed and, for
a full run, appended to BENCHMARKS.md. See benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import math
import os
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import namedtuple
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from machine import bf16_native, cores, cpu, cpu_line, load_line, machine_line
from memory import MB, children_peak_rss, fmt_mb, peak_rss, reap_children

REPO = Path(__file__).resolve().parents[1]
SCRIPT = Path(__file__).resolve()
MEMORY_HEADROOM = 400 * MB
SB3_WORKER = "sb3-worker"  # one process of sb3-nproc
ISA_ENV = {  # what a case's environment sets per ISA; "native" leaves the choice to the libraries
    "native": {},
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"},
}
Window = namedtuple("Window", "start end")  # the measured env steps of every run; end is also each run's budget


def window(args: argparse.Namespace) -> Window:
    return Window(args.learning_starts + args.warmup, args.learning_starts + args.warmup + args.steps)


def process(role: str, rss: int, buffer_bytes: int) -> dict:
    """A process of a case: its peak RSS and the raw size of the replay buffers it holds."""
    return {"role": role, "peak_rss": int(rss), "buffer_bytes": int(buffer_bytes)}


# ============================================================================ cases (each in its own process)
def slackrl_config(args: argparse.Namespace, preset: str, precision: str = "fp32",
                   extra: dict | None = None) -> tuple[dict, object]:
    """The overrides of every case (the presets give the rest), plus a case's own ``extra``, and the TrainConfig."""
    from slackrl.config import build_config

    overrides = {"learning_starts": args.learning_starts, "precision": precision, **(extra or {})}
    if args.checkpoint_every is not None:
        overrides["checkpoint_every"] = args.checkpoint_every
    return overrides, build_config(preset, overrides)


def sb3_train(args: argparse.Namespace) -> dict:
    """One SB3 SAC run with the settings of slackrl's sb3 preset; (time, env step) at every env step."""
    import warnings

    warnings.filterwarnings("ignore")
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger

    if args.threads:
        torch.set_num_threads(args.threads)
    _, cfg = slackrl_config(args, "sb3")
    win, samples, updates = window(args), [], {}

    class Stamp(BaseCallback):
        def _on_step(self) -> bool:  # after env step num_timesteps, before the gradient step that follows it
            samples.append((time.time(), self.num_timesteps))
            if self.num_timesteps in (win.start, win.end):
                updates[self.num_timesteps] = int(self.model._n_updates)
            return True

    model = SAC("MlpPolicy", gym.make(args.task), learning_rate=cfg.lr, buffer_size=min(cfg.buffer_size, win.end),
                learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
                train_freq=1, gradient_steps=cfg.gradient_steps, ent_coef="auto", target_entropy="auto",
                policy_kwargs={"net_arch": list(cfg.hidden)}, seed=args.seed, device="cpu", verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's own would leave a folder in the temp dir
    model.learn(total_timesteps=win.end, callback=Stamp())
    rb = model.replay_buffer
    buffers = sum(getattr(rb, k).nbytes for k in ("observations", "next_observations", "actions", "rewards", "dones",
                                                  "timeouts") if getattr(rb, k, None) is not None)
    return {"layout": f"1 process × {torch.get_num_threads()} threads", "runs": [samples],
            "updates_per_step": (updates.get(win.end, 0) - updates.get(win.start, 0)) / args.steps,
            "processes": [process("process", peak_rss(), buffers)]}


def sb3_parallel(args: argparse.Namespace) -> dict:
    """SB3's sweep layout: N concurrent 1-thread processes (N = cores), each reporting its own peak RSS."""
    n = args.sb3_procs or cores()
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    with tempfile.TemporaryDirectory(prefix="slackrl-bench-sb3-") as tmp:
        paths, procs = [Path(tmp) / f"worker{i}.json" for i in range(n)], []
        for i, path in enumerate(paths):
            with open(path.with_suffix(".log"), "w") as log:
                procs.append(subprocess.Popen(case_command(SB3_WORKER, args, path, args.isa, "--seed", str(i),
                                                           "--threads", "1"), env=env, stdout=log, stderr=log))
        for path, proc in zip(paths, procs):
            if proc.wait() != 0:
                raise RuntimeError(f"SB3 worker exited with {proc.returncode}:\n{path.with_suffix('.log').read_text()}")
        parts = [json.loads(path.read_text()) for path in paths]
    return {"layout": f"{n} processes × 1 thread", "runs": [p["runs"][0] for p in parts],
            "updates_per_step": statistics.fmean(p["updates_per_step"] for p in parts),
            "processes": [dict(p["processes"][0], role="worker") for p in parts]}


def episode_clock(samples: dict[int, list[tuple[float, int]]],
                  first_episode: dict[int, float] | None = None) -> Callable[[list], None]:
    """A records callback that keeps each run's (time, env step) at its episode ends, from the records' own
    ``wall_time``: seconds since the run's trainer started, which is when it emits 'started'. That record's
    arrival anchors the run on this machine's clock, so runs of groups in other processes share one time axis;
    the arrival of 'finished' (which carries no wall_time) closes the run at its budget. ``first_episode`` gets
    each run's wall_time at its first episode's end: its trainer's start-up, a compile included (the trainer
    compiles before its first env step)."""
    from slackrl.records import EpisodeEnded, RunFinished, RunStarted

    origin: dict[int, float] = {}

    def on_records(records: list) -> None:
        for r in records:
            if isinstance(r, RunStarted):
                origin[r.run_id], samples[r.run_id] = time.time(), []
            elif isinstance(r, EpisodeEnded):
                samples[r.run_id].append((origin[r.run_id] + r.wall_time, r.env_step))
                if first_episode is not None:
                    first_episode.setdefault(r.run_id, r.wall_time)
            elif isinstance(r, RunFinished):
                samples[r.run_id].append((time.time(), r.env_steps))
    return on_records


def member_buffer_bytes(args: argparse.Namespace, config) -> int:
    """Raw size of one member's replay buffer (each observation stored once: see slackrl.algo.buffer)."""
    from slackrl.algo.buffer import raw_bytes
    from slackrl.experiments import Budget
    from slackrl.train.envs import task_info
    from slackrl.train.trainer import buffer_capacity

    info = task_info(args.task)
    capacity = buffer_capacity(config, Budget("steps", window(args).end), info.max_episode_steps)
    return raw_bytes(capacity, info.obs_dim, info.act_dim)


def slackrl_sweep(args: argparse.Namespace, preset: str, precision: str, members: int, device: str,
                  extra: dict | None = None) -> dict:
    """``members`` SAC seeds through ``scheduler.run_experiment``, laid out as the scheduler chooses (a single
    group trains in this process, on all cores); ``extra``: the case's own config overrides."""
    import torch

    from slackrl.experiments import Budget, Experiment
    from slackrl.sweep.scheduler import SweepOptions, default_group_size, plan_groups, run_experiment
    from slackrl.train.devices import default_workers, resolve_device

    device = resolve_device(device)
    overrides, config = slackrl_config(args, preset, precision, extra)
    experiment = Experiment(f"bench-{preset}-{precision}-{members}", (args.task,), ("sac",), tuple(range(members)),
                            Budget("steps", window(args).end), preset, overrides, test_episodes=1)
    samples: dict[int, list[tuple[float, int]]] = {}
    first_episode: dict[int, float] = {}
    groups: list[int] = []

    def plan(rows) -> None:  # the group sizes, as the scheduler plans them
        groups.extend(len(g.members) for g in plan_groups(rows, default_group_size(device), ""))

    with tempfile.TemporaryDirectory(prefix="slackrl-bench-") as tmp:
        options = SweepOptions(backend="local", device=device, results_dir=f"{tmp}/results")
        summary = run_experiment(experiment, f"{tmp}/bench.db", options,
                                 on_records=episode_clock(samples, first_episode), on_plan=plan)
        reaped = reap_children(60)  # a child's peak RSS counts in RUSAGE_CHILDREN once it is reaped
    if summary.failed or summary.interrupted:
        raise RuntimeError(f"{len(summary.failed)} of {members} runs failed ({next(iter(summary.failed.values()), '')})"
                           if summary.failed else "the sweep was interrupted")
    workers = min(default_workers(device), len(groups))
    threads = 1 if device.startswith("cuda") else max(cores() // workers, 1)
    group_bytes = max(groups) * member_buffer_bytes(args, config)
    host_bytes = 0 if device.startswith("cuda") else group_bytes
    where = f"{'1 process' if workers == 1 else f'{workers} workers'} × {threads} thread{'s' * (threads > 1)}"
    result = {"layout": f"{len(groups)} group(s) ({'+'.join(map(str, groups))}) in {where}"
                        + ("" if device == "cpu" else f", {device}"),
              "runs": [samples[k] for k in sorted(samples)], "updates_per_step": config.gradient_steps,
              "first_episode_s": max(first_episode.values(), default=math.nan),
              "processes": [process("driver", peak_rss(), host_bytes if workers == 1 else 0)]}
    if workers > 1:  # each worker holds one group at a time; the largest is the one the target judges
        result["processes"].append(process("largest worker" if reaped else "largest reaped worker",
                                           children_peak_rss(), host_bytes))
    if device.startswith("cuda"):
        result["gpu"] = {"name": torch.cuda.get_device_name(), "max_allocated": torch.cuda.max_memory_allocated(),
                         "buffer_bytes": group_bytes}
    from slackrl.algo.compiled import resolve_compile

    result["compile"] = resolve_compile(config.compile, device, config)
    result["auto_compile"] = resolve_compile("auto", device, config)  # what compile = "auto" picks for this config
    return result


def busy_process() -> subprocess.Popen:
    """A competing CPU-bound process (a pure-Python loop, as another user's job would be), until killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def slackrl_beside_busy(args: argparse.Namespace) -> dict:
    """One member, sb3 preset, while :func:`busy_process` competes for the cores."""
    spinner = busy_process()
    try:
        return slackrl_sweep(args, "sb3", "fp32", 1, "cpu") | {"competing": "1 busy process"}
    finally:
        spinner.kill()
        spinner.wait()


@dataclass(frozen=True)
class Case:
    """A benchmark case: its label (formatted with the settings), what it runs, and what it needs."""

    label: str
    run: Callable[[argparse.Namespace], dict]
    vs: str
    """The case whose member-updates/s its ratio is taken against ('sb3-best': the faster SB3 layout)."""
    needs: str = ""
    """'sb3' (stable_baselines3 importable), 'cuda' (a GPU) or 'bf16' (native bf16; elsewhere only if named)."""


CASES: dict[str, Case] = {
    "sb3-1proc": Case("SB3 SAC, 1 process", sb3_train, "sb3-1proc", "sb3"),
    "sb3-nproc": Case("SB3 SAC, {procs} 1-thread processes", sb3_parallel, "sb3-best", "sb3"),
    "slackrl-m1": Case("slackrl, M = 1", lambda a: slackrl_sweep(a, "sb3", "fp32", 1, "cpu"), "sb3-1proc"),
    "slackrl-m1-paper": Case("slackrl, M = 1, paper preset", lambda a: slackrl_sweep(a, "paper", "fp32", 1, "cpu"),
                             "slackrl-m1"),
    "slackrl-m1-paper-no-l2c2": Case("slackrl, M = 1, paper preset without L2C2",
                                     lambda a: slackrl_sweep(a, "paper", "fp32", 1, "cpu", {"l2c2": False}),
                                     "slackrl-m1"),
    "slackrl-sweep": Case("slackrl {members}-member sweep, fp32",
                          lambda a: slackrl_sweep(a, "sb3", "fp32", a.members, "cpu"), "sb3-best"),
    "slackrl-sweep-paper": Case("slackrl {members}-member sweep, paper preset, fp32",
                                lambda a: slackrl_sweep(a, "paper", "fp32", a.members, "cpu"), "slackrl-sweep"),
    "slackrl-sweep-bf16": Case("slackrl {members}-member sweep, bf16",
                               lambda a: slackrl_sweep(a, "sb3", "bf16", a.members, "cpu"), "sb3-best", "bf16"),
    "slackrl-m1-compiled": Case("slackrl, M = 1, compiled",
                                lambda a: slackrl_sweep(a, "sb3", "fp32", 1, "cpu", {"compile": "on"}), "slackrl-m1"),
    "slackrl-m1-paper-compiled": Case("slackrl, M = 1, paper preset, compiled",
                                      lambda a: slackrl_sweep(a, "paper", "fp32", 1, "cpu", {"compile": "on"}),
                                      "slackrl-m1-paper"),
    "slackrl-sweep-paper-compiled": Case("slackrl {members}-member sweep, paper preset, fp32, compiled",
                                         lambda a: slackrl_sweep(a, "paper", "fp32", a.members, "cpu",
                                                                 {"compile": "on"}), "slackrl-sweep-paper"),
    "slackrl-m1-busy": Case("slackrl, M = 1, beside a busy process", slackrl_beside_busy, "slackrl-m1"),
    "slackrl-gpu": Case("slackrl {gpu_members}-member group, GPU",
                        lambda a: slackrl_sweep(a, "sb3", "fp32", a.gpu_members, "cuda"), "sb3-best", "cuda"),
}
TARGETS = [  # (case, reference case, goal, claim)
    ("slackrl-m1", "sb3-1proc", 1.3, "one member fp32 ≥ 1.3 × SB3 1 process"),
    ("slackrl-sweep", "sb3-best", 1.3, "{members}-member sweep fp32 ≥ 1.3 × SB3's best layout on {cores} cores"),
    ("slackrl-sweep-bf16", "sb3-best", 2.5, "{members}-member sweep bf16 ≥ 2.5 × SB3's best layout (where bf16 is native)"),
    ("slackrl-m1-paper", "slackrl-m1", 0.9, "paper preset, one member ≥ 0.9 × the sb3 preset's"),
    ("slackrl-sweep-paper", "slackrl-sweep", 0.9, "paper preset, {members}-member sweep ≥ 0.9 × the sb3 preset's"),
    ("slackrl-m1-paper-compiled", "slackrl-m1-paper", 1.4, "paper preset compiled, one member ≥ 1.4 × eager"),
    ("slackrl-sweep-paper-compiled", "slackrl-sweep-paper", 1.4,
     "paper preset compiled, {members}-member sweep ≥ 1.4 × eager"),
    ("slackrl-m1-paper-compiled", "slackrl-m1", 0.55, "paper preset compiled, one member ≥ 0.55 × the eager sb3 preset's"),
    ("slackrl-sweep-paper-compiled", "slackrl-sweep", 0.55,
     "paper preset compiled, {members}-member sweep ≥ 0.55 × the eager sb3 preset's"),
    ("slackrl-m1-compiled", "slackrl-m1", 1.1, "sb3 preset compiled ≥ 1.1 × eager (else auto must keep it eager)"),
    ("slackrl-m1-busy", "slackrl-m1", 0.5, "one member beside a busy process ≥ 0.5 × its quiet rate"),
]
COMPILED_PAIRS = [("slackrl-m1-compiled", "slackrl-m1"), ("slackrl-m1-paper-compiled", "slackrl-m1-paper"),
                  ("slackrl-sweep-paper-compiled", "slackrl-sweep-paper")]
"""(compiled case, the same case eager): whether compile = "auto" picks the faster of the two is reported."""
COLD_COMPILE_S = 120.0
"""Seconds a worker may take to compile its update with an empty inductor cache (2 cores)."""
COMPILED_HEADROOM = 550 * MB
"""Peak RSS over the replay buffers allowed a process that compiled its update (torch._dynamo, inductor, the
compiled kernels), against MEMORY_HEADROOM for an eager one."""


def run_child(args: argparse.Namespace) -> int:
    """One case in this process: check the ISA torch took, write the case's result as JSON. OpenMP's waits are
    set as `slackrl train` sets them, before torch loads."""
    from slackrl.train.runtime import prefer_passive_waits

    prefer_passive_waits()
    import torch

    took = torch.backends.cpu.get_cpu_capability()
    if args.isa != "native" and took.lower() != args.isa:
        sys.exit(f"--isa {args.isa}: torch took {took} (ATEN_CPU_CAPABILITY={os.environ.get('ATEN_CPU_CAPABILITY')})")
    started = time.time()
    result = sb3_train(args) if args.case == SB3_WORKER else CASES[args.case].run(args)
    result.update(isa=took, case_wall_s=time.time() - started)
    Path(args.result).write_text(json.dumps(result))
    return 0


# ============================================================================ measuring (in the driver)
def throughput(runs: list[list[tuple[float, int]]], win: Window) -> dict:
    """Env-steps/s of all runs of a case over the measured window.

    Runs that trained side by side are summed over their common window (each run's env step interpolated
    between its samples); runs that overlapped for less than half a window fall back to all measured steps
    / (last end − first start), the 'span'."""
    spans = [s for s in (sorted(tuple(p) for p in run if win.start <= p[1] <= win.end) for run in runs)
             if len(s) >= 2 and s[-1][0] > s[0][0]]
    if not spans:
        return {"env_rate": math.nan, "how": "no samples in the window", "runs": 0, "per_run_median": math.nan}
    t0, t1 = max(s[0][0] for s in spans), min(s[-1][0] for s in spans)
    if t1 - t0 >= 0.5 * statistics.median(s[-1][0] - s[0][0] for s in spans):
        rate = sum(np.interp(t1, *zip(*s)) - np.interp(t0, *zip(*s)) for s in spans) / (t1 - t0)
        how = f"common window of {t1 - t0:.1f} s"
    else:
        first, last = min(s[0][0] for s in spans), max(s[-1][0] for s in spans)
        rate, how = sum(s[-1][1] - s[0][1] for s in spans) / (last - first), f"span of {last - first:.1f} s"
    per_run = [(s[-1][1] - s[0][1]) / (s[-1][0] - s[0][0]) for s in spans]
    return {"env_rate": float(rate), "how": how, "runs": len(spans), "per_run_median": statistics.median(per_run)}


def summarise(result: dict, win: Window) -> dict:
    """A case's result with its rates and its process furthest above its buffers ('worst', by 'over' bytes)."""
    out = {k: v for k, v in result.items() if k != "runs"} | throughput(result["runs"], win)
    out["worst"] = max(out["processes"], key=lambda p: p["peak_rss"] - p["buffer_bytes"])
    out["over"] = out["worst"]["peak_rss"] - out["worst"]["buffer_bytes"]
    out["updates_rate"] = out["env_rate"] * out["updates_per_step"]
    return out


def finite_median(values) -> float:
    """The median of the finite values (statistics.median is not defined with NaNs among them), NaN if none."""
    finite = [v for v in values if math.isfinite(v)]
    return statistics.median(finite) if finite else math.nan


def combine_rounds(rounds: list[dict]) -> dict:
    """One case over ``--rounds``: the median rates and start-up (``first_episode_s``, of the rounds that have
    one); memory of the round with the largest RSS − buffers."""
    return max(rounds, key=lambda r: r["over"]) | {"env_rate": statistics.median(r["env_rate"] for r in rounds),
                                                    "updates_rate": statistics.median(r["updates_rate"] for r in rounds),
                                                    "round_rates": [r["updates_rate"] for r in rounds],
                                                    "first_episode_s": finite_median(
                                                        r.get("first_episode_s", math.nan) for r in rounds)}


def round_schedule(cases: list[str], isas: list[str], rounds: int) -> list[tuple[str, str]]:
    """(ISA, case) in running order: every round runs each ISA's cases, every other round in reverse order
    (A B B A …), so that a drift in the machine's speed that is linear over a pair of rounds reaches a case
    and its reference alike."""
    return [(isa, n) for r in range(rounds) for isa in isas for n in (cases if r % 2 == 0 else cases[::-1])]


def paired_ratio(rates: list[float], ref_rates: list[float]) -> tuple[float, list[float]]:
    """A case against its reference over ``--rounds``: the median of the per-round ratios (each round's case
    against the same round's reference, measured minutes apart rather than tens of minutes), and those ratios.
    When a round of either is missing the rounds cannot be paired: the ratio of the medians, and no list."""
    if len(rates) == len(ref_rates) and all(x > 0 for x in ref_rates):
        per_round = [a / b for a, b in zip(rates, ref_rates)]
        return statistics.median(per_round), per_round
    return statistics.median(rates) / statistics.median(ref_rates), []


def case_command(name: str, args: argparse.Namespace, result: Path, isa: str, *extra: str) -> list[str]:
    settings = ["--task", args.task, "--learning-starts", args.learning_starts, "--warmup", args.warmup, "--steps",
                args.steps, "--members", args.members, "--gpu-members", args.gpu_members, "--isa", isa]
    settings += ["--sb3-procs", args.sb3_procs] if args.sb3_procs else []
    settings += ["--checkpoint-every", args.checkpoint_every] if args.checkpoint_every is not None else []
    return [sys.executable, str(SCRIPT), "--case", name, "--result", str(result), *map(str, settings), *extra]


def run_case(name: str, isa: str, args: argparse.Namespace, workdir: Path) -> dict:
    """The case in its own process group with the ISA's variables (and only those) set; its result, or 'error'."""
    result, log = workdir / f"{name}-{isa}.json", workdir / f"{name}-{isa}.log"
    env = {k: v for k, v in os.environ.items() if k not in ISA_ENV["avx2"]} | ISA_ENV[isa]
    with open(log, "w") as out:
        proc = subprocess.Popen(case_command(name, args, result, isa), env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True, cwd=REPO)
    try:
        code = proc.wait(args.case_timeout)
    except (subprocess.TimeoutExpired, KeyboardInterrupt) as exc:
        os.killpg(proc.pid, signal.SIGKILL)  # the case and every process it started
        proc.wait()
        if isinstance(exc, KeyboardInterrupt):
            raise
        code = "timeout"
    if code != 0 or not result.exists():
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-25:])
        return {"error": f"{'timed out' if code == 'timeout' else f'exited with {code}'}; log {log}:\n{tail}"}
    return json.loads(result.read_text())


# ============================================================================ report
def ratio_text(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.2f}×"


def reference(results: dict, isa: str, ref: str) -> tuple[str | None, float | None]:
    """(case, member-updates/s) of a reference under one ISA; 'sb3-best' is the faster SB3 layout."""
    have = [(results[(isa, n)]["updates_rate"], n) for n in (("sb3-nproc", "sb3-1proc") if ref == "sb3-best" else (ref,))
            if (isa, n) in results]
    return (max(have)[1], max(have)[0]) if have else (None, None)


def ratio_to(results: dict, isa: str, case: dict, ref: str) -> tuple[float | None, list[float]]:
    """A case's ratio to its reference under one ISA (:func:`paired_ratio`), or None without a reference."""
    name, rate = reference(results, isa, ref)
    if not rate:
        return None, []
    return paired_ratio(case["round_rates"], results[(isa, name)]["round_rates"])


def row(label: str, s: dict, ref_label: str, ratio: float | None) -> dict:
    """One case's row of the table."""
    worst = f"({s['worst']['role']})"
    return {"case": label, "ISA": s["isa"], "layout": s["layout"], "env-steps/s": s["env_rate"],
            "member-updates/s": s["updates_rate"], "ratio": ratio_text(ratio),
            "vs": ref_label, "peak RSS": ", ".join(f"{p['role']} {fmt_mb(p['peak_rss'])}" for p in s["processes"]),
            "buffers (raw)": f"{fmt_mb(s['gpu']['buffer_bytes'])} on GPU" if s.get("gpu")
            else f"{fmt_mb(s['worst']['buffer_bytes'])} {worst}",
            "RSS − buffers": f"{fmt_mb(s['over'])} {worst}" + (" (host; not judged)" if s.get("gpu") else "")}


def target_lines(args, labels: dict, results: dict, isas: list[str]) -> list[str]:
    """PASS/FAIL (or n/a) for every target under every ISA, and for memory."""
    lines, fill = [], {"members": args.members, "cores": cores()}
    for isa in isas:
        for case, ref_case, goal, claim in TARGETS:
            s, (ref, ref_rate) = results.get((isa, case)), reference(results, isa, ref_case)
            took = s["isa"] if s else isa
            if case == "slackrl-sweep-bf16" and not bf16_native(isa):
                verdict, value = "n/a", f"bf16 is not native under {took}"
            elif s is None or not ref_rate:
                verdict, value = "n/a", "not measured"
            else:
                r, per_round = ratio_to(results, isa, s, ref_case)
                verdict = "PASS" if r >= goal else "FAIL"
                rates = f"{s['updates_rate']:.1f} / {ref_rate:.1f} member-updates/s of {labels[ref]}"
                value = (f"{ratio_text(r)}, the median of the rounds' {', '.join(ratio_text(x) for x in per_round)} "
                         f"(medians {rates})" if len(per_round) > 1 else f"{ratio_text(r)} ({rates})")
            lines.append(f"- **{verdict}** [{took}] {claim.format(**fill)}: {value}")
    for isa in isas:
        lines += auto_lines(labels, results, isa) + compile_time_lines(labels, results, isa)
    judged = [(n, s) for (_, n), s in results.items() if n.startswith("slackrl") and not s.get("gpu")]
    if judged:
        name, s = max(judged, key=lambda c: c[1]["over"] - headroom(c[1]))
        lines.append(f"- **{'PASS' if s['over'] <= headroom(s) else 'FAIL'}** memory: every slackrl process's peak "
                     f"RSS ≤ its replay buffers' raw size + 400 MB (+ 550 MB compiled): worst RSS − buffers "
                     f"{fmt_mb(s['over'])} ({labels[name]} [{s['isa']}], {s['worst']['role']})")
    return lines


def compile_time_lines(labels: dict, results: dict, isa: str) -> list[str]:
    """For every compiled case measured beside its eager twin: how long its slowest trainer took from its start to
    its first episode's end against the eager twin's (the median of the rounds; every round compiles into an empty
    cache), the difference being the cold compile, against :data:`COLD_COMPILE_S`."""
    lines = []
    for compiled, _, on, off in measured_pairs(results, isa):
        if not all(math.isfinite(s.get("first_episode_s", math.nan)) for s in (on, off)):
            continue
        took = on["first_episode_s"] - off["first_episode_s"]
        lines.append(f"- **{'PASS' if took <= COLD_COMPILE_S else 'FAIL'}** [{on['isa']}] cold compile ≤"
                     f" {COLD_COMPILE_S:.0f} s, {labels[compiled]}: the first episode ended"
                     f" {on['first_episode_s']:.1f} s after the trainer started, {off['first_episode_s']:.1f} s eager:"
                     f" about {took:.0f} s of compiling")
    return lines


def headroom(s: dict) -> int:
    """The memory a case's processes may hold above their replay buffers: more when they compiled the update."""
    return COMPILED_HEADROOM if s.get("compile") == "on" else MEMORY_HEADROOM


def measured_pairs(results: dict, isa: str) -> list[tuple[str, str, dict, dict]]:
    """(compiled case, eager case, their results) of every pair of :data:`COMPILED_PAIRS` measured under ``isa``."""
    return [(compiled, eager, results[(isa, compiled)], results[(isa, eager)]) for compiled, eager in COMPILED_PAIRS
            if (isa, compiled) in results and (isa, eager) in results]


def auto_lines(labels: dict, results: dict, isa: str) -> list[str]:
    """For every compiled case measured beside its eager twin: what compile = "auto" picks, and whether that is the
    faster of the two."""
    lines = []
    for compiled, eager, on, off in measured_pairs(results, isa):
        if "auto_compile" not in on:
            continue
        faster = "on" if on["updates_rate"] > off["updates_rate"] else "off"
        verdict = "PASS" if on["auto_compile"] == faster else "FAIL"
        lines.append(f"- **{verdict}** [{on['isa']}] compile = \"auto\" for {labels[eager]}: picks "
                     f"'{on['auto_compile']}'; measured compiled {on['updates_rate']:.1f} against eager "
                     f"{off['updates_rate']:.1f} member-updates/s, so '{faster}' is the faster")
    return lines


def report(args, labels: dict, results: dict, skipped: dict, isas: list[str], header: list[str]) -> str:
    """The whole report as Markdown, the table through the report's Markdown writer: printed, and appended."""
    import pandas as pd

    from slackrl.report.tables import markdown

    rows, notes = [], []
    for isa, name in [(i, n) for i in isas for n in CASES if (i, n) in results or (i, n) in skipped]:
        if (isa, name) in skipped:
            rows.append({"case": labels[name], "ISA": isa, "layout": skipped[(isa, name)]})
            continue
        s = results[(isa, name)]
        ref, _ = reference(results, isa, CASES[name].vs)
        rows.append(row(labels[name], s, labels.get(ref, "—"), ratio_to(results, isa, s, CASES[name].vs)[0]))
        per_round = ", ".join(f"{x:.1f}" for x in s["round_rates"])
        notes.append(f"{name} [{s['isa']}]: {s['runs']} run(s), {s['how']}, median per run {s['per_run_median']:.1f} "
                     f"env-steps/s, updates per env step {s['updates_per_step']:.3f}, case wall {s['case_wall_s']:.0f} s"
                     + (f"; member-updates/s per round {per_round}" if len(s["round_rates"]) > 1 else ""))
        if s.get("gpu"):
            notes.append(f"{name}: {s['gpu']['name']}, torch.cuda.max_memory_allocated "
                         f"{fmt_mb(s['gpu']['max_allocated'])}; host RSS holds the CUDA runtime and is not judged")
    return "\n".join([*header, "", markdown(pd.DataFrame(rows)), "Targets:", "",
                      *target_lines(args, labels, results, isas), "", "Notes:", "", *[f"- {n}" for n in notes], ""])


# ============================================================================ driver
def skip_reason(name: str, isa: str, args: argparse.Namespace, cuda: bool) -> str | None:
    needs = CASES[name].needs
    if needs == "sb3" and importlib.util.find_spec("stable_baselines3") is None:
        return "stable_baselines3 is not importable: install the bench extra (`make bench`)"
    if needs == "cuda" and not cuda:
        return "no CUDA device"
    if needs == "bf16" and not bf16_native(isa) and args.cases == "all":
        return f"bf16 is not native under {isa} (name it in --cases to run it)"
    return None


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.case:
        return run_child(args)
    import torch

    win, cuda, model = window(args), torch.cuda.is_available(), cpu()[0]
    isas = ["native", "avx2"] if args.isa == "avx2" else ["native"]
    named = list(CASES) if args.cases == "all" else [c.strip() for c in args.cases.split(",") if c.strip()]
    if unknown := [c for c in named if c not in CASES]:
        print(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}", file=sys.stderr)
        return 2
    labels = {n: c.label.format(members=args.members, gpu_members=args.gpu_members, procs=args.sb3_procs or cores())
              for n, c in CASES.items()}
    python = os.path.relpath(sys.executable) if sys.executable.startswith(str(REPO)) else sys.executable
    command = shlex.join([python, os.path.relpath(SCRIPT), *(sys.argv[1:] if argv is None else argv)])
    started, load_before = dt.datetime.now(dt.timezone.utc), load_line()
    print(f"slackrl throughput benchmark, {args.task}: {args.steps} measured env steps per run after "
          f"{win.start} (budget {win.end}), ISA {', '.join(isas)}; {cpu_line()}, torch {torch.__version__}; load "
          f"average {load_before}" + ("\n--quick: a smoke run; its numbers say nothing about throughput" * args.quick))

    rounds: dict[tuple[str, str], list[dict]] = {}
    skipped: dict[tuple[str, str], str] = {}
    workdir = Path(tempfile.mkdtemp(prefix="slackrl-bench-"))
    schedule = round_schedule(named, isas, args.rounds)
    for i, (isa, name) in enumerate(schedule, 1):
        step = f"[{i}/{len(schedule)}] {name} [{isa}]:"
        if (isa, name) in skipped:
            continue
        if why := skip_reason(name, isa, args, cuda):
            skipped[(isa, name)] = f"skipped: {why}"
            print(f"{step} {skipped[(isa, name)]}")
            continue
        print(f"{step} {labels[name]} ...", flush=True)
        t = time.time()
        try:
            result = run_case(name, isa, args, workdir)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        if "error" in result:
            skipped[(isa, name)] = "FAILED"
            print(f"    FAILED after {time.time() - t:.0f} s: {result['error']}", flush=True)
            continue
        s = summarise(result, win)
        rounds.setdefault((isa, name), []).append(s)
        print(f"    {time.time() - t:.0f} s: {s['updates_rate']:.1f} member-updates/s ({s['layout']}; {s['how']}; "
              f"{model}, torch {torch.__version__}, ISA {s['isa']})", flush=True)
    failed = "FAILED" in skipped.values()
    if not failed:
        shutil.rmtree(workdir, ignore_errors=True)

    results = {key: combine_rounds(runs) for key, runs in rounds.items()}
    took = sorted({s["isa"] for s in results.values()}) or ["none measured"]
    header = [f"## {started:%Y-%m-%d %H:%M} UTC — throughput, {args.task}, {model}, ISA {' and '.join(took)}, torch "
              f"{torch.__version__}" + (" (--quick)" if args.quick else ""), "",
              f"- CPU: {cpu_line()}; ISA torch used: {', '.join(took)}; torch {torch.__version__}",
              f"- Machine: {machine_line()}", f"- Command: `{command}`",
              f"- Settings: SAC, sb3 preset unless a case says paper (256-256 nets, batch 256, replay capacity min(1e6, "
              f"budget)), 1 update per env step; learning_starts {args.learning_starts}, warm-up {args.warmup}, "
              f"{args.steps} measured env steps per run (budget {win.end}); slackrl checkpoint_every "
              f"{'default' if args.checkpoint_every is None else args.checkpoint_every}; rounds {args.rounds}",
              f"- Load average: {load_before} before, {load_line()} after ({cores()} cores)"]
    text = report(args, labels, results, skipped, isas, header)
    print("\n" + text)
    target = None if args.no_markdown else args.markdown or (None if args.quick else REPO / "BENCHMARKS.md")
    if target is not None:
        with open(target, "a") as f:
            f.write("\n" + text)
        print(f"appended to {target}")
    else:
        print(f"not appended to BENCHMARKS.md ({'--no-markdown' if args.no_markdown else '--quick'})")
    return 1 if failed else 0


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Throughput of slackrl's member-batched SAC against Stable-Baselines3 SAC.",
                                epilog=f"cases, in order: {', '.join(CASES)}. See benchmarks/README.md.")
    p.add_argument("--quick", action="store_true", help="a smoke run (learning_starts 100, warm-up 50, 100 measured "
                   "steps); appends nothing unless --markdown is given")
    p.add_argument("--steps", type=int, help="env steps measured per run after learning_starts + warm-up (default 1000)")
    p.add_argument("--learning-starts", type=int, help="random-action env steps before the first update (default 1000)")
    p.add_argument("--warmup", type=int, help="env steps after learning_starts that are not measured (default 300)")
    p.add_argument("--members", type=int, default=12, help="members of the slackrl CPU sweeps (default 12)")
    p.add_argument("--gpu-members", type=int, default=24, help="members of the GPU group (default 24)")
    p.add_argument("--sb3-procs", type=int, help="SB3 1-thread processes (default: os.cpu_count())")
    p.add_argument("--checkpoint-every", type=int, help="slackrl checkpoint_every (default slackrl's; 0: none)")
    p.add_argument("--rounds", type=int, help="run the case list N times, interleaved; report medians and judge each "
                   "ratio by the median of its rounds' ratios (default 3; --quick: 1)")
    p.add_argument("--cases", default="all", help=f"comma-separated subset of: {', '.join(CASES)} (default all)")
    p.add_argument("--isa", choices=tuple(ISA_ENV), default="native",
                   help="avx2: run the cases natively, then again with torch, oneDNN and MKL held to AVX2")
    p.add_argument("--task", default="Hopper-v4", help="gymnasium task (default Hopper-v4)")
    p.add_argument("--markdown", type=Path, help="append the report here (default BENCHMARKS.md; --quick: nowhere)")
    p.add_argument("--no-markdown", action="store_true", help="print only; append nothing")
    p.add_argument("--case-timeout", type=float, help="seconds per case before it is killed (default 3600)")
    for hidden, kind, default in (("--case", str, None), ("--result", str, None), ("--seed", int, 0), ("--threads", int, 0)):
        p.add_argument(hidden, type=kind, default=default, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    for name, full, small in (("steps", 1000, 100), ("learning_starts", 1000, 100), ("warmup", 300, 50),
                              ("rounds", 3, 1), ("case_timeout", 3600.0, 900.0)):
        if getattr(args, name) is None:
            setattr(args, name, small if args.quick else full)
    for name in ("steps", "members", "gpu_members", "rounds"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be a positive integer")
    if args.learning_starts < 0 or args.warmup < 0:
        p.error("--learning-starts and --warmup must be ≥ 0")
    return args


if __name__ == "__main__":
    sys.exit(main())
