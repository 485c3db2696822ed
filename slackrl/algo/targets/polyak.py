"""Target-network updates for member-batched parameters (leading member axis M)."""

from __future__ import annotations

from typing import Any, Protocol, Sequence

import torch

from slackrl.algo.optim.base import member_view


class TargetUpdate(Protocol):
    """Moves target parameters towards online parameters, member by member."""

    def update(self, active: torch.Tensor | None = None) -> None: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class PolyakTarget:
    """θ̄ ← (1 − τ) θ̄ + τ θ for the members where ``active`` is True."""

    def __init__(self, online: Sequence[torch.Tensor], target: Sequence[torch.Tensor], tau: float) -> None:
        self.online = list(online)
        self.target = list(target)
        self.tau = tau

    @torch.no_grad()
    def update(self, active: torch.Tensor | None = None) -> None:
        if active is None:
            torch._foreach_lerp_(self.target, self.online, self.tau)
            return
        for theta, theta_bar in zip(self.online, self.target):
            moved = theta_bar.lerp(theta, self.tau)
            theta_bar.copy_(torch.where(member_view(active, theta_bar), moved, theta_bar))

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        return None
