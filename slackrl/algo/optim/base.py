"""Member-batched optimisers.

Every parameter carries a leading member axis ``M`` (one member = one run). The optimisers here keep
every piece of state with that same leading axis, step counts included, so that

* each member's update depends on its own gradients only (nothing is pooled across members),
* a member can be frozen for a step (``step(active=mask)``): its weights and state do not move, and
* checkpoint code can slice ``state[...][m]`` to save or restore a single member.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Callable, Iterable

import numpy as np
import torch


def member_view(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Reshape a per-member vector ``x`` of shape (M,) to broadcast against ``like`` of shape (M, ...)."""
    return x.view((x.shape[0],) + (1,) * (like.dim() - 1))


def stat_axes(p: torch.Tensor) -> int:
    """How many leading axes of ``p`` own separate robust statistics (AdaTerm's and the target rules' D, w, ν).

    The batched layers' parameters are 4-D, (M, C, rows, cols): member and copy, the critics Q_1 … Q_C (SAC's
    twins by default) being the copies of one tensor, so each (member, copy) slice is one parameter tensor of one network and keeps
    its own statistics (2). Any other parameter, such as ln α of shape (M,), keeps them per member (1).
    """
    return 2 if p.dim() == 4 else 1


def stat_shape(p: torch.Tensor) -> tuple[int, ...]:
    """The shape of a per-slice statistic of ``p``: (M, C) for the batched layers' parameters, else (M,)."""
    return tuple(p.shape[: stat_axes(p)])


def stat_mean(x: torch.Tensor, like: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``x`` over every axis but the leading statistic axes of ``like`` (default ``x``) → ``stat_shape``."""
    shape = stat_shape(x if like is None else like)
    return x.reshape(*shape, -1).mean(dim=-1)


def stat_view(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Reshape a per-slice statistic ``v`` (``stat_shape(like)``) to broadcast against ``like``."""
    return v.view(tuple(v.shape) + (1,) * (like.dim() - v.dim()))


def member_medians(stats: list[torch.Tensor]) -> np.ndarray:
    """Per member, the median of every slice's value in ``stats`` (tensors of shape (M,) or (M, C)) → (M,)."""
    members = stats[0].shape[0]
    values = torch.cat([s.detach().reshape(members, -1) for s in stats], dim=1)
    return np.asarray(np.median(values.to(torch.float64).cpu().numpy(), axis=1))


class BatchedOptimizer:
    """The small part of ``torch.optim.Optimizer`` the learner uses: ``param_groups``, ``state``, ``zero_grad``,
    ``state_dict``. Not a subclass on purpose: constructing a ``torch.optim.Optimizer`` imports
    ``torch._dynamo`` (about 70 MB of resident memory in every worker process) for features unused here."""

    def __init__(self, params: Iterable[torch.Tensor], defaults: dict[str, Any]) -> None:
        params = list(params)
        if not params:
            raise ValueError("optimizer got an empty parameter list")
        self.defaults = dict(defaults)
        self.param_groups: list[dict[str, Any]] = [dict(self.defaults, params=params)]
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = defaultdict(dict)

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if set_to_none:
                    p.grad = None
                elif p.grad is not None:
                    p.grad.zero_()

    def step(self, active: torch.Tensor | None = None) -> None:
        """One update of the members where ``active`` is True (all members when None): each optimiser's own."""
        raise NotImplementedError

    def whole_steps(self) -> list[Callable[..., None]]:
        """The optimiser's steady-state step per parameter group as a function of whole tensors, for
        ``torch.compile`` to fuse (see :meth:`use_whole_steps`); empty where eager is already one fused kernel."""
        return []

    def use_whole_steps(self, steps: list[Callable[..., None]]) -> None:
        """Run ``steps`` (:meth:`whole_steps`, compiled) for the steady state from now on."""
        if steps:
            raise ValueError(f"{type(self).__name__} has no whole-tensor step")

    def rehearse_whole_steps(self) -> None:
        """Run the whole-tensor steps in use once on copies (compiling them), changing nothing; none here."""

    def dof_statistics(self) -> list[torch.Tensor]:
        """The degrees of freedom ν of each parameter tensor, (M,) or (M, C); empty for an optimiser without ν and
        before its first step."""
        return [self.state[p]["dof"] for p in self._params() if "dof" in self.state[p]]

    def _params(self) -> list[torch.Tensor]:
        return [p for group in self.param_groups for p in group["params"]]

    def state_dict(self) -> dict[str, Any]:
        """Copies of every state tensor by parameter index, and the hyperparameters."""
        return {
            "state": {i: {k: v.clone() for k, v in self.state[p].items()} for i, p in enumerate(self._params()) if self.state[p]},
            "param_groups": [{k: v for k, v in g.items() if k != "params"} for g in self.param_groups],
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        params = self._params()
        for group, saved in zip(self.param_groups, state_dict["param_groups"]):
            group.update(saved)
        self.state = defaultdict(dict)
        for i, tensors in state_dict["state"].items():
            p = params[int(i)]
            self.state[p] = {k: v.clone().to(p.device) for k, v in tensors.items()}
