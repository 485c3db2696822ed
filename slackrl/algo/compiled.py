"""The update's loss functions under ``torch.compile`` (``compile = "on"``), and what ``"auto"`` means per device.

Compiled: the critic loss (with its no-gradient TD target), the actor loss and the temperature/Δ losses, each one
graph, forward and backward (AOTAutograd), with the random draws made outside so each member's streams move as in
the eager update. The optimisers' and the target rule's steady-state steps (every member active) are compiled too,
from their whole-tensor formulations (AdaTerm's and AT-/CAT-soft's; Adam and Polyak averaging are one fused kernel
each already); their masked steps stay eager. ``torch._dynamo`` is imported here, and only when something is compiled:
it costs about 115 MB of resident memory per process (torch._dynamo, inductor and the sympy they load;
BENCHMARKS.md).
"""

from __future__ import annotations

import shutil
from typing import Any, Callable, TypeVar, cast

import torch

from slackrl.config import TrainConfig

F = TypeVar("F", bound=Callable[..., Any])

COMPILE_CHOICES = ("off", "on", "auto")


def elementwise_heavy(config: TrainConfig) -> bool:
    """Whether the update's element-wise work (RMSNorm, AdaTerm, a robust target rule, L2C2) is what fusion saves:
    the paper preset's shape of update, not the sb3 one's (matmuls and one fused Adam kernel)."""
    return config.norm == "rmsnorm" or config.l2c2


def has_cpu_compiler() -> bool:
    """Whether inductor can build CPU kernels here (it needs a C++ compiler on the PATH)."""
    return any(shutil.which(name) for name in ("g++", "c++", "clang++"))


def resolve_compile(requested: str, device: torch.device | str, config: TrainConfig) -> str:
    """'on' or 'off': what ``requested`` ('auto', 'on' or 'off') means for ``config`` on ``device``.

    'auto' is 'on' on a CPU with a C++ compiler for an element-wise heavy config (:func:`elementwise_heavy`: the
    paper preset's update measured 1.3-1.5x faster compiled on an AVX2 EPYC) and on a CUDA device (where each eager
    kernel launch costs more than its arithmetic; `make bench-gpu` measures it); 'off' elsewhere, including the sb3
    preset on a CPU, whose matmul-bound update measured 0.85x compiled (BENCHMARKS.md)."""
    if requested not in COMPILE_CHOICES:
        raise ValueError(f"compile {requested!r}: expected 'off', 'on' or 'auto'")
    if requested != "auto":
        return requested
    device = torch.device(device)
    if device.type == "cuda":
        return "on"
    return "on" if device.type == "cpu" and has_cpu_compiler() and elementwise_heavy(config) else "off"


def compile_functions(functions: tuple[F, ...], device: torch.device) -> tuple[F, ...]:
    """Each of ``functions`` under torch.compile: one graph each (``fullgraph``, a graph break is an error), static
    shapes, and on CUDA CUDA graphs of the compiled kernels (``mode="reduce-overhead"``).

    First forgets every earlier compiled graph of this process (``torch._dynamo.reset``): dynamo keeps the graphs
    of one function's code for every learner it has seen (a worker trains group after group) and stops compiling
    after 8 of them; an earlier learner still in use compiles again on its next update, from the disk cache."""
    import torch._dynamo  # deferred on purpose: see the module docstring

    torch._dynamo.reset()
    mode = compile_mode(device)
    return tuple(cast(F, torch.compile(fn, fullgraph=True, dynamic=False, mode=mode)) for fn in functions)


def scratch_copy(t: torch.Tensor) -> torch.Tensor:
    """A copy of ``t`` that a compiled function's guards cannot tell from it (same type, dtype, shape, strides and
    ``requires_grad``): what a graph can be compiled on without touching the original."""
    copy = t.detach().clone()
    if isinstance(t, torch.nn.Parameter):
        return torch.nn.Parameter(copy, requires_grad=t.requires_grad)
    return copy.requires_grad_(t.requires_grad)


def compile_mode(device: torch.device) -> str:
    """torch.compile's mode: CUDA graphs on a CUDA device ('reduce-overhead'), inductor's kernels alone elsewhere."""
    return "reduce-overhead" if torch.device(device).type == "cuda" else "default"


def mark_step(device: torch.device) -> None:
    """Tell CUDA graphs that a new update begins (the previous update's outputs have been read)."""
    if device.type == "cuda":
        torch.compiler.cudagraph_mark_step_begin()  # type: ignore[no-untyped-call]  # untyped in torch
