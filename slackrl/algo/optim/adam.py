"""Adam for member-batched parameters: one call of PyTorch's fused kernel over every member's slices."""

from __future__ import annotations

from typing import Any, Iterable

import torch

from slackrl.algo.optim.base import BatchedOptimizer


class BatchedAdam(BatchedOptimizer):
    """Adam (Kingma & Ba 2015) with per-member step counts and an ``active`` member mask.

    One call of PyTorch's fused Adam kernel (``torch._fused_adam_``, what ``torch.optim.Adam(fused=True)``
    runs) over every member's slice of every parameter: one pass over memory per step, and each member's
    slice carries its own step count, so its update equals ``torch.optim.Adam`` on that member alone.
    Inactive members are simply left out of the call: their weights and state do not move.
    """

    def __init__(
        self,
        params: Iterable[torch.Tensor],
        lr: float = 3e-4,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps))
        self._slices: dict[tuple[int, ...], tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]] = {}

    def init_state(self, p: torch.Tensor) -> None:
        """Fresh state of parameter ``p`` for every member (checkpoint restore fills single slots)."""
        self.state[p]["step"] = torch.zeros(p.shape[0], dtype=torch.float32, device=p.device)
        self.state[p]["exp_avg"] = torch.zeros_like(p, memory_format=torch.contiguous_format)
        self.state[p]["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.contiguous_format)
        self._slices.clear()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._slices.clear()

    def _member_slices(self, params: list[torch.Tensor], members: tuple[int, ...]) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
        """Per-member views of weights, moments and step counts (cached: the tensors are updated in place)."""
        key = (id(params[0]), len(params), *members)
        if key not in self._slices:
            states = [self.state[p] for p in params]
            self._slices[key] = (
                [p.data[m] for p in params for m in members],
                [s["exp_avg"][m] for s in states for m in members],
                [s["exp_avg_sq"][m] for s in states for m in members],
                [s["step"][m] for s in states for m in members],
            )
        return self._slices[key]

    @torch.no_grad()
    def step(self, active: torch.Tensor | None = None) -> None:
        """Apply one update to the members where ``active`` is True (all members when None)."""
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            for p in params:
                if not self.state[p]:
                    self.init_state(p)
            count = params[0].shape[0]
            members = tuple(range(count)) if active is None else tuple(torch.as_tensor(active).cpu().nonzero().flatten().tolist())
            if not members:
                continue
            weights, exp_avgs, exp_avg_sqs, steps = self._member_slices(params, members)
            grads = [g[m] for g in (p.grad.contiguous() for p in params) for m in members]  # the kernel reads flat memory
            beta1, beta2 = group["betas"]
            torch._foreach_add_(steps, 1.0)
            torch._fused_adam_(
                weights, grads, exp_avgs, exp_avg_sqs, [], steps, lr=group["lr"], beta1=beta1, beta2=beta2,
                weight_decay=0.0, eps=group["eps"], amsgrad=False, maximize=False,
            )
            for p in params:  # the kernel writes through raw pointers: tell the bf16 weight copies (nets.py)
                torch.autograd.graph.increment_version(p)
        return None
